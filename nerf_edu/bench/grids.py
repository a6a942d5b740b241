"""``nerf-edu bench grids`` — Chapters 5–6: dense grids and the multiresolution hash encoding.

Records (one per measured point):

- ``method="hash <impl> fwd|fwd+bwd"``: samples/s of :class:`~nerf_edu.fields.HashGrid`
  (instant-ngp's 16 levels × 2 features, T = 2^19) for each implementation — the custom
  scatter Function (dense or sparse gradient), plain autograd, ``embedding_bag`` — and of a
  dense :class:`~nerf_edu.fields.VoxelGrid` (``grid_sample``);
- ``kind="collisions"``: per level, vertices, slots, collisions measured and expected, for
  T = 2^14 … 2^22;
- ``kind="memory"``: parameters and bytes of a dense grid against resolution, beside the hash
  grid's, which stops growing at L·T·F;
- ``kind="fit"``: the Fig. 2 comparison on the built-in scene — frequency encoding + MLP, dense
  grid, hash grid, hash grid with a larger table — PSNR against seconds and steps, from
  :func:`fit_field`, the short training loop shared with ``bench skip``.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import torch

from nerf_edu import kernels
from nerf_edu.fields import HashGrid, NeRFField, NGPField, VoxelField, VoxelGrid
from nerf_edu.fields.hashgrid import HASH_IMPLEMENTATIONS
from nerf_edu.instrument import Report, Stopwatch, measure, progress, record
from nerf_edu.render.occupancy import OccupancyGrid, render_packed, render_packed_image

__all__ = [
    "COLUMNS",
    "FIG2_MODELS",
    "NGP_HASH",
    "bench_fig2",
    "bench_log2t",
    "bench_voxel_vs_mlp",
    "bench_collisions",
    "bench_encoding_speed",
    "bench_memory",
    "build_model",
    "fit_field",
    "plot",
    "plot_fits",
    "render_view",
    "run",
    "time_to_reach",
]

COLUMNS = ["method", "kind", "params", "steps", "seconds", "psnr", "samples_per_second",
           "samples", "log2_hashmap_size", "resolution", "collisions", "expected"]

NGP_HASH = {"otype": "HashGrid", "n_levels": 16, "n_features_per_level": 2,
            "log2_hashmap_size": 19, "base_resolution": 16, "per_level_scale": 1.3819128799677345}


# --------------------------------------------------------------------------------------------
# Encoding speed, collisions, memory
# --------------------------------------------------------------------------------------------


def bench_encoding_speed(n_points: int = 2**16, repeats: int = 3,
                         config: Mapping[str, Any] = NGP_HASH) -> list[dict]:
    """Samples/s of the hash encoding's forward and forward+backward per implementation — the
    fused CPU kernel (where it could be built), the torch reference ``scatter`` (the default
    before the kernel, and on CUDA), plain autograd, ``embedding_bag`` — and of a 128³×4 dense
    grid, all measured in this one run; ``speedup_vs_autograd`` and ``speedup_vs_scatter`` are
    the time ratios to those two."""
    gen = torch.Generator().manual_seed(0)
    points = torch.rand(n_points, 3, generator=gen)
    upstream = torch.randn(n_points, config["n_levels"] * config["n_features_per_level"],
                           generator=gen)
    # "auto" is "fused" where it applies; the fused kernel has dense gradients only
    variants = [(impl, sparse) for impl in HASH_IMPLEMENTATIONS for sparse in (False, True)
                if impl != "auto" and not (impl in ("autograd", "fused") and sparse)
                and (impl != "fused" or kernels.available())]
    encoders: list[tuple[str, torch.nn.Module]] = [
        (f"hash {impl}{' sparse-grad' if sparse else ''}",
         HashGrid.from_config(config, implementation=impl, sparse_grad=sparse))
        for impl, sparse in variants
    ]
    encoders.append(("voxel 128^3x4 grid_sample", VoxelGrid(128, 4)))
    out = []
    for name, enc in progress(encoders, desc="encoding speed"):
        up = upstream[:, : enc.out_dim] if enc.out_dim <= upstream.shape[1] else None

        def forward(enc=enc):
            with torch.no_grad():
                return enc(points)

        def forward_backward(enc=enc, up=up):
            for p in enc.parameters():
                p.grad = None
            y = enc(points)
            (y * up).sum().backward() if up is not None else y.sum().backward()

        for mode, fn in (("fwd", forward), ("fwd+bwd", forward_backward)):
            t = measure(fn, repeats=repeats, warmup=1)
            out.append(record(f"{name} {mode}", seconds=t.min, kind="speed", mode=mode,
                              samples=n_points, samples_per_second=n_points / t.min,
                              params=sum(p.numel() for p in enc.parameters())))
    for mode in ("fwd", "fwd+bwd"):
        base = next(r for r in out if r["method"] == f"hash autograd {mode}")
        scatter = next(r for r in out if r["method"] == f"hash scatter {mode}")
        for r in out:
            if r["mode"] == mode:
                r["speedup_vs_autograd"] = base["seconds"] / r["seconds"]
                r["speedup_vs_scatter"] = scatter["seconds"] / r["seconds"]
    return out


def bench_collisions(log2_sizes=(14, 16, 18, 20, 22), n_points: int = 2**16) -> list[dict]:
    """Collisions per level among the vertices that ``n_points`` uniform points touch (what a
    batch reads), for instant-ngp's 16 levels at each T; measured and expected (uniform hash)."""
    points = torch.rand(n_points, 3, generator=torch.Generator().manual_seed(1))
    out = []
    for log2 in progress(log2_sizes, desc="collisions"):
        grid = HashGrid.from_config({**NGP_HASH, "log2_hashmap_size": log2})
        with Stopwatch() as sw:
            rows = grid.count_collisions(points)
        for row in rows:
            out.append(record(f"hash T=2^{log2}", seconds=sw.seconds / len(rows),
                              kind="collisions", log2_hashmap_size=log2, **row,
                              collision_fraction=row["collisions"] / row["vertices"]))
    return out


def bench_memory(resolutions=(16, 32, 64, 128, 256, 512), n_features: int = 4) -> list[dict]:
    """Parameters and bytes against resolution: a dense N³ grid (F = 4) against a hash grid whose
    finest level is N (16 levels × 2 features, T = 2^19). Sizes only; nothing is allocated for
    the dense grids beyond what fits."""
    from nerf_edu.fields.voxel import voxel_memory_bytes

    out = []
    for n in resolutions:
        params = n_features * (n + 1) ** 3
        out.append(record(f"voxel F={n_features}", seconds=0.0, kind="memory", resolution=n,
                          params=params, bytes=voxel_memory_bytes(n, n_features)))
        hg = HashGrid(16, 2, 19, min(16, n), finest_resolution=n) if n > 16 else \
            HashGrid(1, 2, 19, n, per_level_scale=1.0)
        out.append(record("hash L=16 F=2 T=2^19", seconds=0.0, kind="memory", resolution=n,
                          params=hg.n_params(), bytes=hg.memory_bytes()))
    return out


# --------------------------------------------------------------------------------------------
# Training on the built-in scene (Fig. 2) — the short loop `bench skip` shares
# --------------------------------------------------------------------------------------------

#: The Fig. 2 contenders on the CPU: name -> (kind, config). Parameter counts are printed by
#: the bench; "frequency" is NeRF's field with its positional encoding (Chapter 3).
FIG2_MODELS: dict[str, tuple[str, dict]] = {
    "frequency + MLP": ("nerf", {
        "pos_encoding": {"otype": "Frequency", "n_frequencies": 8},
        "dir_encoding": {"otype": "SphericalHarmonics", "degree": 4},
        "mlp": {"width": 192, "depth": 5, "skips": [2], "density_activation": "softplus"}}),
    "dense grid 40^3": ("voxel", {
        "encoding": {"otype": "VoxelGrid", "resolution": 40, "n_features": 4}}),
    "hash T=2^14": ("ngp", {"encoding": {**NGP_HASH, "n_levels": 8, "log2_hashmap_size": 14,
                                         "per_level_scale": 1.5}}),
    "hash T=2^17": ("ngp", {"encoding": {**NGP_HASH, "n_levels": 8, "log2_hashmap_size": 17,
                                         "per_level_scale": 1.5}}),
}


def build_model(kind: str, config: Mapping[str, Any], aabb: torch.Tensor, seed: int = 0
                ) -> torch.nn.Module:
    """``"nerf"`` → :class:`NeRFField` (aabb to [−1, 1]³), ``"ngp"`` → :class:`NGPField`,
    ``"voxel"`` → :class:`VoxelField` (aabb to [0, 1]³), initialised from ``seed`` (the global
    random state is left as it was)."""
    cfg = {**config, "aabb": [list(map(float, c)) for c in aabb]}
    classes = {"nerf": NeRFField, "ngp": NGPField, "voxel": VoxelField}
    if kind not in classes:
        raise ValueError(f"build_model: kind must be one of {sorted(classes)}, got {kind!r}")
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return classes[kind].from_config(cfg)


def _density_fn(field):
    if hasattr(field, "density"):
        return field.density
    return lambda x: field(x, torch.zeros_like(x))[0]


def render_view(field, origins, directions, aabb, *, step_size, grid=None, epsilon=1e-4,
                background=None, chunk=4096):
    """Render an image's rays (H, W, 3) through
    :func:`~nerf_edu.render.occupancy.render_packed_image`: ``(rgb (H, W, 3), samples)``."""
    out = render_packed_image(field, origins, directions, aabb, step_size=step_size, grid=grid,
                              epsilon=epsilon, density_fn=_density_fn(field),
                              background=background, chunk=chunk)
    return out.rgb, out.samples


def fit_steps(
    field: torch.nn.Module,
    data,
    *,
    steps: int,
    method: str,
    batch_rays: int = 1024,
    lr: float = 1e-2,
    step_size: float | None = None,
    use_grid: bool = True,
    epsilon: float = 0.0,
    grid_resolution: int = 32,
    grid_every: int = 8,
    aabb_scale: float = 1.0,
    eval_every: int | None = None,
    eval_views: int = 1,
    seed: int = 0,
    show_progress: bool = True,
) -> Iterator[dict | None]:
    """Train ``field`` on ``data`` (a :class:`nerf_edu.data.Dataset`) with the packed renderer:
    sample rays → march (occupancy grid when ``use_grid``) → terminate early (``epsilon``) →
    query field → composite → MSE → Adam step; the grid is updated every ``grid_every`` steps
    (over all cells during its first 256 steps, instant-ngp's warm-up). Evaluates PSNR on
    ``eval_views`` held-out views every ``eval_every`` steps (and at the end); returns one
    record per evaluation with ``seconds`` (training time only; ``cpu_seconds`` the CPU time the
    process spent in those steps, all threads), ``steps``, ``psnr``,
    ``samples`` per ray and ``params``.

    ``aabb_scale`` > 1 (a real capture such as the fox) gives the occupancy grid instant-ngp's
    cascades. ``step_size`` defaults to the box diagonal / 96. Defaults chosen for short CPU
    runs: the grid is updated every 8 steps (instant-ngp: 16), and early termination is off
    (``epsilon=0``): its density-only pass costs about as much as it saves while the field is
    still semi-transparent (``bench skip`` measures it).

    A generator: it yields after every step — the evaluation record after an evaluation, else
    None — so that :func:`fit_interleaved` can take several fields one step at a time.
    :func:`fit_field` runs it to the end and returns the records.
    """
    from nerf_edu.run.metrics import psnr
    from nerf_edu.train.rendering import ray_bounds

    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    aabb, bg = data.aabb, data.background
    step_size = step_size or float((aabb[1] - aabb[0]).norm()) / 96
    grid = (OccupancyGrid.for_scene(aabb, aabb_scale, resolution=grid_resolution)
            if use_grid else None)
    origins, directions, colors = data.train.all_rays()
    near, far = ray_bounds(origins, directions, aabb, 0.05)
    if hasattr(field, "param_groups"):
        optimizer = torch.optim.Adam(field.param_groups(lr), betas=(0.9, 0.99), eps=1e-15)
    else:
        optimizer = torch.optim.Adam(field.parameters(), lr=lr)
    density = _density_fn(field)
    params = sum(p.numel() for p in field.parameters())
    eval_every = eval_every or steps
    seconds, cpu_seconds, samples_since, rays_since = 0.0, 0.0, 0, 0
    for step in progress(range(1, steps + 1), desc=method, disable=not show_progress):
        with Stopwatch() as sw:
            if grid is not None and (step - 1) % grid_every == 0:
                grid.update(step, density, step_size, generator=gen)
            idx = torch.randint(origins.shape[0], (batch_rays,), generator=gen)
            out = render_packed(field, origins[idx], directions[idx], near[idx], far[idx],
                                step_size=step_size, grid=grid, epsilon=epsilon,
                                density_fn=density, background=bg)
            loss = torch.mean((out.rgb - colors[idx]) ** 2)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
        seconds += sw.seconds
        cpu_seconds += sw.cpu_seconds
        samples_since += out.samples_evaluated
        rays_since += batch_rays
        if step % eval_every == 0 or step == steps:
            field.eval()
            scores = []
            for v in range(min(eval_views, len(data.val))):
                o, d = data.val.rays(v)
                rgb, _ = render_view(field, o, d, aabb, step_size=step_size, grid=grid,
                                     epsilon=epsilon, background=bg)
                scores.append(psnr(rgb, data.val.images[v]))
            field.train()
            samples = samples_since / max(1, rays_since)
            samples_since = rays_since = 0
            yield record(method, seconds=seconds, cpu_seconds=cpu_seconds,
                         psnr=float(sum(scores) / len(scores)),
                         steps=step, params=params, kind="fit", samples=samples,
                         loss=loss.item(), fraction_occupied=(
                             grid.fraction_occupied() if grid is not None else 1.0))
        else:
            yield None


def fit_field(field: torch.nn.Module, data, **kwargs) -> list[dict]:
    """Train ``field`` on ``data`` (:func:`fit_steps`, same arguments) and return one record
    per evaluation."""
    return [r for r in fit_steps(field, data, **kwargs) if r is not None]


def fit_interleaved(jobs: Sequence[tuple[torch.nn.Module, dict]], data,
                    desc: str = "fits") -> list[dict]:
    """Train several fields on ``data`` one step each in turn (``jobs``: ``(field, kwargs of
    fit_steps)``), so that a change of the machine's load during the run slows all of them
    alike and the ratios of their training times are measured in one run. Records of each job
    in the order of ``jobs``; each run is what :func:`fit_field` gives up to the interleaving of
    the global random stream (deterministic for a given list of jobs)."""
    runs = [fit_steps(field, data, **{**kw, "show_progress": False}) for field, kw in jobs]
    histories: list[list[dict]] = [[] for _ in runs]
    active = list(range(len(runs)))
    total = sum(int(kw["steps"]) for _, kw in jobs)
    with progress(total=total, desc=desc) as bar:
        while active:
            for i in list(active):
                try:
                    rec = next(runs[i])
                except StopIteration:
                    active.remove(i)
                    continue
                bar.update(1)
                if rec is not None:
                    histories[i].append(rec)
    return [r for h in histories for r in h]


def time_to_reach(history: list[dict], target_psnr: float, key: str = "seconds") -> float:
    """Seconds (or another cumulative ``key``, e.g. ``steps``) of training until the first
    evaluation at or above ``target_psnr``, linearly interpolated between evaluations
    (``inf`` if never reached)."""
    prev_s, prev_p = 0.0, -math.inf
    for r in history:
        if r["psnr"] >= target_psnr:
            if not math.isfinite(prev_p):
                return float(r[key])
            frac = (target_psnr - prev_p) / max(r["psnr"] - prev_p, 1e-12)
            return prev_s + frac * (r[key] - prev_s)
        prev_s, prev_p = float(r[key]), r["psnr"]
    return math.inf


def bench_fig2(fast: bool = False, models: Mapping[str, tuple[str, dict]] | None = None,
               steps: int | None = None, scene_size: int | None = None) -> list[dict]:
    """The Fig. 2 comparison on the built-in ``shapes`` scene, all through one renderer
    (same rays, samples, occupancy grid and early termination), so only the field differs."""
    data = _scene(fast, scene_size)
    steps = steps or (40 if fast else 600)
    jobs = [(build_model(kind, cfg, data.aabb),
             dict(steps=steps, method=name, lr=5e-3 if kind == "nerf" else 1e-2,
                  batch_rays=256 if fast else 1024, eval_every=max(1, steps // 8)))
            for name, (kind, cfg) in (models or FIG2_MODELS).items()]
    out = fit_interleaved(jobs, data, desc="Fig. 2 (interleaved)")
    target = max(r["psnr"] for r in out if r["method"] == next(iter(models or FIG2_MODELS)))
    for name in dict.fromkeys(r["method"] for r in out):
        hist = [r for r in out if r["method"] == name]
        hist[-1]["time_to_frequency_psnr"] = time_to_reach(hist, target)
        hist[-1]["cpu_time_to_frequency_psnr"] = time_to_reach(hist, target, key="cpu_seconds")
        hist[-1]["steps_to_frequency_psnr"] = time_to_reach(hist, target, key="steps")
    return out


def _scene(fast: bool, scene_size: int | None = None):
    from nerf_edu.train import TrainConfig, load_dataset

    return load_dataset(TrainConfig(scene="shapes", scene_size=scene_size or (32 if fast else 64)))


def bench_voxel_vs_mlp(fast: bool = False, resolutions=None, steps: int | None = None
                       ) -> list[dict]:
    """Chapter 5: a :class:`VoxelField` at several resolutions against Chapter 3's NeRF MLP
    (the trainer's default field: 6 frequencies, 64×4) on the built-in scene, same renderer,
    rays and steps. One record per evaluation (``kind="fit"``) plus ``resolution``,
    ``grid_bytes`` (the grid's parameters) and ``seconds_per_step``."""
    from nerf_edu.train import TrainConfig

    data = _scene(fast)
    steps = steps or (60 if fast else 500)
    resolutions = resolutions or ((8, 16, 32) if fast else (8, 16, 32, 64, 96))
    runs = [(f"voxel {n}^3", "voxel", {"encoding": {"otype": "VoxelGrid", "resolution": n,
                                                    "n_features": 4}}, n) for n in resolutions]
    runs.append(("MLP (Chapter 3)", "nerf", TrainConfig().field_config(), None))
    out = []
    for name, kind, cfg, n in runs:
        field = build_model(kind, cfg, data.aabb)
        hist = fit_field(field, data, steps=steps, method=name, lr=5e-3 if kind == "nerf"
                         else 1e-2, batch_rays=256 if fast else 1024,
                         eval_every=max(1, steps // 4))
        grid_bytes = field.encoding.memory_bytes() if kind == "voxel" else 0
        for r in hist:
            r.update(resolution=n, grid_bytes=grid_bytes,
                     seconds_per_step=hist[-1]["seconds"] / steps)
        out += hist
    return out


def bench_log2t(fast: bool = False, log2_sizes=None, steps: int | None = None) -> list[dict]:
    """Chapter 6: PSNR against the table size, log2 T in 14…22, for the 8-level hash field of
    :data:`FIG2_MODELS` at equal steps (``kind="log2t"``, last evaluation of each)."""
    data = _scene(fast)
    steps = steps or (40 if fast else 400)
    log2_sizes = log2_sizes or ((14, 18, 22) if fast else (14, 16, 18, 20, 22))
    kind, cfg = FIG2_MODELS["hash T=2^14"]
    fields = [build_model(kind, {**cfg, "encoding": {**cfg["encoding"],
                                                     "log2_hashmap_size": log2}}, data.aabb)
              for log2 in log2_sizes]
    jobs = [(field, dict(steps=steps, method=f"hash T=2^{log2}",
                         batch_rays=256 if fast else 1024, eval_every=steps))
            for field, log2 in zip(fields, log2_sizes, strict=True)]
    finals = fit_interleaved(jobs, data, desc="log2 T (interleaved)")
    return [{**rec, "kind": "log2t", "log2_hashmap_size": log2,
             "table_params": field.encoding.n_params(), "seconds_per_step": rec["seconds"] / steps}
            for rec, field, log2 in zip(finals, fields, log2_sizes, strict=True)]


# --------------------------------------------------------------------------------------------
# run / plot
# --------------------------------------------------------------------------------------------


def run(fast: bool = False) -> Report:
    report = Report("grids")
    report.extend(bench_encoding_speed(n_points=2**14 if fast else 2**17,
                                       repeats=2 if fast else 5))
    report.extend(bench_collisions((14, 18, 22) if fast else (14, 16, 18, 20, 22),
                                   n_points=2**14 if fast else 2**17))
    report.extend(bench_memory())
    report.extend(bench_fig2(fast))
    report.extend(bench_log2t(fast))
    report.notes.append("speed: samples/s on this machine's CPU threads; ratios from one run")
    return report


def plot(report: Report, path=None):
    """Five panels: encoding samples/s, collisions per level against T, memory against
    resolution, and Fig. 2: PSNR against training seconds and against CPU seconds."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 5, figsize=(26, 4.6))
    speed = report.where(kind="speed")
    names = [r["method"] for r in speed]
    axes[0].barh(range(len(speed)), [r["samples_per_second"] for r in speed], color=[
        "tab:blue" if r["mode"] == "fwd" else "tab:orange" for r in speed])
    axes[0].set_yticks(range(len(speed)), names, fontsize=7)
    axes[0].set_xscale("log")
    axes[0].set_xlabel("samples per second [1/s] (blue fwd, orange fwd+bwd)")
    axes[0].set_ylabel("encoding")
    axes[0].set_title("encoding throughput (CPU)")
    coll = report.where(kind="collisions")
    for log2 in sorted({r["log2_hashmap_size"] for r in coll}):
        rows = [r for r in coll if r["log2_hashmap_size"] == log2]
        line, = axes[1].plot([r["level"] for r in rows],
                             [r["collision_fraction"] for r in rows], "o-", ms=3,
                             label=f"T=2^{log2}")
        axes[1].plot([r["level"] for r in rows],
                     [r["expected"] / r["vertices"] for r in rows], "--", color=line.get_color(),
                     lw=0.8)
    axes[1].set_xlabel("level l [index] (resolution grows ×1.38 per level)")
    axes[1].set_ylabel("colliding vertices / touched vertices [dimensionless]")
    axes[1].set_title("hash collisions (dashed: uniform-hash expectation)")
    axes[1].legend(fontsize=7)
    mem = report.where(kind="memory")
    for name in dict.fromkeys(r["method"] for r in mem):
        rows = [r for r in mem if r["method"] == name]
        axes[2].loglog([r["resolution"] for r in rows], [r["bytes"] / 2**20 for r in rows],
                       "o-", label=name)
    axes[2].set_xlabel("finest resolution N [cells per axis]")
    axes[2].set_ylabel("parameters memory [MiB]")
    axes[2].set_title("memory against resolution")
    axes[2].legend(fontsize=7)
    fits = report.where(kind="fit")
    for name in dict.fromkeys(r["method"] for r in fits):
        rows = [r for r in fits if r["method"] == name]
        axes[3].plot([r["seconds"] for r in rows], [r["psnr"] for r in rows], "o-", ms=3,
                     label=f"{name} ({rows[-1]['params'] / 1e3:.0f}k params)")
    axes[3].set_xlabel("training time [s]")
    axes[3].set_ylabel("held-out PSNR [dB]")
    axes[3].set_title("Fig. 2 on the built-in scene")
    axes[3].legend(fontsize=7)
    for name in dict.fromkeys(r["method"] for r in fits):
        rows = [r for r in fits if r["method"] == name]
        axes[4].plot([r["cpu_seconds"] for r in rows], [r["psnr"] for r in rows], "o-", ms=3,
                     label=name)
    axes[4].set_xlabel("CPU time of the training steps [s] (all threads)")
    axes[4].set_ylabel("held-out PSNR [dB]")
    axes[4].set_title("Fig. 2 against CPU time (robust to other load)")
    axes[4].legend(fontsize=7)
    from matplotlib.ticker import NullFormatter

    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.xaxis.set_minor_formatter(NullFormatter())
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=110)
    return fig


def plot_fits(records: list[dict], ax=None, x: str = "seconds", title: str | None = None):
    """PSNR against ``x`` (training seconds or steps), one line per method."""
    import matplotlib.pyplot as plt

    if ax is None:
        _, ax = plt.subplots(figsize=(6, 4))
    for name in dict.fromkeys(r["method"] for r in records):
        rows = [r for r in records if r["method"] == name]
        ax.plot([r[x] for r in rows], [r["psnr"] for r in rows], "o-", ms=3,
                label=f"{name} ({rows[-1]['params'] / 1e3:.0f}k params)")
    ax.set_xlabel({"seconds": "training time [s]", "steps": "training steps [count]",
                   "cpu_seconds": "CPU time of the training steps [s] (all threads)"}.get(x, x))
    ax.set_ylabel("held-out PSNR [dB]")
    ax.set_title(title or f"PSNR against {x}")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    return ax.figure
