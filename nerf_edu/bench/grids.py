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
  grid, hash grid, hash grid with a larger table — PSNR against seconds and steps, each field
  trained by the trainer itself (:class:`~nerf_edu.train.Training`, ``nerf-edu train``'s
  settings: :func:`fit_config`), interleaved one step each (:func:`fit_interleaved`, which
  ``bench skip`` and Chapter 5 use too).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from nerf_edu import kernels
from nerf_edu.fields import HashGrid, VoxelGrid
from nerf_edu.fields.hashgrid import HASH_IMPLEMENTATIONS
from nerf_edu.fields.voxel import voxel_memory_bytes
from nerf_edu.instrument import Report, Stopwatch, measure, progress, record
from nerf_edu.render.occupancy import render_packed_image
from nerf_edu.train import TrainConfig, Training, load_dataset

__all__ = [
    "COLUMNS",
    "FAST_STEPS",
    "FIG2_MODELS",
    "FIT_SAMPLES",
    "GRID_LR",
    "MLP_LR",
    "MLP_FIELD",
    "NGP_HASH",
    "RECORD",
    "bench_fig2",
    "fig2_summary",
    "bench_log2t",
    "bench_voxel_vs_mlp",
    "bench_collisions",
    "bench_encoding_speed",
    "bench_memory",
    "changed_options",
    "fit_config",
    "fit_field",
    "fit_interleaved",
    "fit_scene",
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
# Training on the built-in scene (Fig. 2, Chapter 5): the trainer's own steps
# --------------------------------------------------------------------------------------------

#: Learning rates of the fits: the grids train at instant-ngp's 1e-2; Fig. 2's MLP behind the
#: frequency encoding diverges at the CLI's default 5e-3 (held-out PSNR 8.5 → 1.2 dB after ~45
#: steps, loss 0.05 → 0.29, measured at 32 px) and learns fastest at 2e-3 of
#: {5e-3, 2e-3, 1e-3}. Each decays exponentially to the CLI's ``lr_final`` (5e-4) over the
#: run, as ``nerf-edu train --lr LR`` does.
GRID_LR, MLP_LR = 1e-2, 2e-3

#: The 8-level hash field of Chapter 6's table-size study (``bench_log2t``), of ``bench skip``
#: and of Chapter 6's exercise: L = 8 levels × F = 2, T = 2^14, N 16 … 273 (b = 1.5).
HASH_FIELD: tuple[str, dict, dict] = (
    "ngp", {"encoding": {**NGP_HASH, "n_levels": 8, "log2_hashmap_size": 14,
                         "per_level_scale": 1.5}}, {"lr": GRID_LR})

#: Finest resolution of Fig. 2's 16-level hash grids: that of :data:`HASH_FIELD` (16 · 1.5^7),
#: cells of about a quarter of a pixel's footprint at 64 px.
FIG2_FINEST = 273


def _fig2_hash(log2: int) -> dict:
    from nerf_edu.fields.hashgrid import growth_factor

    return {"encoding": {**NGP_HASH, "log2_hashmap_size": log2,
                         "per_level_scale": growth_factor(16, FIG2_FINEST, 16)}}


#: The Fig. 2 contenders, as instant-ngp measured them: name -> (``--model``, ``--field``,
#: other options) of ``nerf-edu train``. Only the field (and its learning rate) differs;
#: everything else is the trainer's default for ``--model ngp``: renderer, occupancy grid
#: (updated every 16 steps), step size (diagonal / 256), Adam and the decaying schedule.
#: As in the paper, the frequency encoding (its (b)) sits in front of a large MLP — NeRF's
#: 8 layers of 256 — so that its trainable parameters match those of the hash grid with
#: T = 2^14 (its (e): 16 levels × 2 features, a tiny MLP; the table holds nearly all of them);
#: the dense grid (c) and the larger table T = 2^19 (f) complete the figure. The grids train
#: at instant-ngp's 1e-2; the MLP at :data:`MLP_LR`.
FIG2_MODELS: dict[str, tuple[str, dict, dict]] = {
    "frequency + MLP": ("ngp", {"encoding": {"otype": "Frequency", "n_frequencies": 8},
                                "density_mlp": {"width": 256, "depth": 8}}, {"lr": MLP_LR}),
    "dense grid 40^3": ("voxel", {
        "encoding": {"otype": "VoxelGrid", "resolution": 40, "n_features": 4}},
        {"lr": GRID_LR}),
    "hash T=2^14": ("ngp", _fig2_hash(14), {"lr": GRID_LR}),
    "hash T=2^19": ("ngp", _fig2_hash(19), {"lr": GRID_LR}),
}
#: What FAST mode trains of Fig. 2: all but the largest table, whose 9 M parameters the CPU
#: zeroes and updates every step (the full-size record has every field).
FIG2_FAST_MODELS = {k: v for k, v in FIG2_MODELS.items() if k != "hash T=2^19"}
#: Fig. 2's two fields of similar parameter counts whose training times the paper compares.
FIG2_PAIR = ("frequency + MLP", "hash T=2^14")
#: Seeds of the Fig. 2 runs (each trains every field; means and spreads are over these).
FIG2_SEEDS = (0, 1, 2)
#: Held-out views every evaluation of the benchmark fits scores, and the pixels per view of
#: Fig. 2's periodic evaluations (every other pixel of each axis at 64 px, a quarter of that
#: at FAST's 32 px; the final evaluation scores every pixel): the frequency field's large MLP
#: makes evaluations as costly as steps.
FIT_VIEWS, FIT_EVAL_PIXELS = 4, 1024

#: Field evaluations per step of the fits (``--batch-samples``, see :func:`fit_config`). In FAST
#: mode Fig. 2 and the table sizes, trained once per seed, take an eighth of that and
#: :data:`FIG2_FAST_STEPS` steps: the frequency field's large MLP would take most of CI's
#: minutes.
FIT_SAMPLES, FAST_SAMPLES = 2**14, 2**11
FIG2_FAST_STEPS = 40
#: Steps of the fits in FAST mode (the full runs: Fig. 2 and log2 T 400, Chapter 5 500).
FAST_STEPS = 120


def fit_config(model: str, field: Mapping[str, Any], *, steps: int, fast: bool = False,
               **options: Any):
    """The :class:`~nerf_edu.train.TrainConfig` of one benchmark fit: ``nerf-edu train
    --model MODEL --field FIELD --steps STEPS --batch-samples 16384`` on the built-in
    ``shapes`` scene (32 px in FAST mode, else the default 64), one validation view scored 8
    times over the run, ``options`` on top; every other option is the CLI's default.

    The budget of 2^14 field evaluations per step is instant-ngp's way of sizing a batch (the
    trainer's default on real captures): ~115 rays per step while the occupancy grid has not
    pruned yet (every ray takes ~142 samples), ~1300 once it has (~12 per ray). A fixed 256
    rays learned less in the same steps (600 steps at 64 px: hash 20.2 against 23.1 dB,
    frequency 22.6 against 24.6 dB)."""
    settings = dict(model=model, field=copy.deepcopy(dict(field)), steps=steps,
                    scene="shapes", scene_size=32 if fast else 64,
                    batch_samples=FIT_SAMPLES,
                    eval_every=max(1, steps // 8), eval_views=1, checkpoint_every=steps)
    return TrainConfig(**{**settings, **options})


def changed_options(config) -> dict:
    """The options of ``config`` that differ from ``TrainConfig()``'s (``field`` as given)."""
    default = TrainConfig(model=config.model).to_dict()
    return {k: v for k, v in config.to_dict().items() if v != default[k] or k == "model"}


def fit_interleaved(configs: Mapping[str, Any], data, desc: str = "fits"
                    ) -> tuple[list[dict], dict]:
    """Train each of ``configs`` (name -> TrainConfig) on ``data`` with the trainer
    (:class:`~nerf_edu.train.Training`), one step of each in turn, so that a change of the
    machine's load during the run slows all of them alike and the ratios of their training
    times are measured in one run. Each run is exactly what ``train(config)`` gives: its
    random draws come from its own generator.

    Returns ``(records, runs)``: one record per evaluation, in the order of ``configs`` — the
    trainer's metrics record (``seconds`` and ``cpu_seconds`` of the steps so far, ``psnr``,
    ``samples_per_ray``, …) with ``method`` the name, ``steps``, ``params``, ``kind="fit"``,
    ``samples`` per ray and ``options`` (the non-default options) — and the
    :class:`~nerf_edu.train.Training` of each name (its trained fields)."""
    runs = {name: Training(cfg, dataset=data) for name, cfg in configs.items()}
    steps = {name: run.steps() for name, run in runs.items()}
    records: dict[str, list[dict]] = {name: [] for name in runs}
    with progress(total=sum(cfg.steps for cfg in configs.values()), desc=desc) as bar:
        while steps:
            for name in list(steps):
                step = next(steps[name], None)
                if step is None:
                    del steps[name]
                    continue
                bar.update(1)
                if step.evaluation is not None:
                    records[name].append(_fit_record(name, step.evaluation, runs[name]))
    return [r for name in runs for r in records[name]], runs


def _fit_record(name: str, evaluation: dict, run) -> dict:
    field = run.fields["field"]
    return {**evaluation, "method": name, "kind": "fit", "steps": evaluation["step"],
            "samples": evaluation["samples_per_ray"],
            "params": sum(p.numel() for p in field.parameters()),
            "options": changed_options(run.config)}


def fit_field(config, data) -> list[dict]:
    """The evaluation records of one config trained alone (:func:`fit_interleaved`)."""
    return fit_interleaved({"fit": config}, data, desc=config.method)[0]


def render_view(field, origins, directions, aabb, *, step_size, grid=None, epsilon=1e-4,
                background=None, chunk=4096):
    """Render an image's rays (H, W, 3) through
    :func:`~nerf_edu.render.occupancy.render_packed_image`: ``(rgb (H, W, 3), samples)``."""
    out = render_packed_image(field, origins, directions, aabb, step_size=step_size, grid=grid,
                              epsilon=epsilon, density_fn=field.density,
                              background=background, chunk=chunk)
    return out.rgb, out.samples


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


def bench_fig2(fast: bool = False, models: Mapping[str, tuple[str, dict, dict]] | None = None,
               steps: int | None = None, scene_size: int | None = None, seeds=None,
               eval_views: int = FIT_VIEWS, pair: tuple[str, str] = FIG2_PAIR,
               runs: dict | None = None) -> list[dict]:
    """Fig. 2 on the built-in ``shapes`` scene: each of ``models`` (default
    :data:`FIG2_MODELS`, :data:`FIG2_FAST_MODELS` in FAST mode) trained by the trainer with
    ``nerf-edu train``'s settings
    (:func:`fit_config`), interleaved, for the same number of steps, once per seed in
    ``seeds`` (default :data:`FIG2_SEEDS`); every evaluation scores ``eval_views`` held-out
    views. Records: every evaluation (``kind="fit"``, with ``seed``), then per seed one
    ``kind="fig2"`` record per model, read two ways against the first model of ``pair`` (the
    frequency encoding):

    - **the paper's protocol** — equal steps: ``seconds``, ``cpu_seconds`` and ``psnr`` at the
      last step, and ``time_ratio`` / ``cpu_time_ratio``, the frequency field's training time
      over this model's, with ``psnr_gap`` (this model's final PSNR minus the frequency
      field's);
    - **the stricter view** — time to a common PSNR, the lower of the two final PSNRs
      (``common_psnr``): ``time_to_common_psnr`` (this model) and
      ``frequency_time_to_common_psnr``, with their CPU-time and steps counterparts
      (``inf`` if never reached) — the speed-up is their ratio.

    ``runs``, a dict, receives the trained :class:`~nerf_edu.train.Training` of each model
    (of the last seed), e.g. to render them."""
    data = fit_scene(fast, scene_size)
    steps = steps or (FIG2_FAST_STEPS if fast else 400)
    models = models or (FIG2_FAST_MODELS if fast else FIG2_MODELS)
    seeds = FIG2_SEEDS if seeds is None else seeds
    reference = pair[0]
    fits, summaries = [], []
    for seed in seeds:
        configs = {name: fit_config(model, field, steps=steps, fast=fast,
                                    scene_size=scene_size or (32 if fast else 64), seed=seed,
                                    eval_views=eval_views,
                                    eval_every=max(1, steps // (2 if fast else 8)),
                                    eval_pixels=FIT_EVAL_PIXELS // (4 if fast else 1),
                                    **{"batch_samples": FAST_SAMPLES if fast else FIT_SAMPLES,
                                       **options})
                   for name, (model, field, options) in models.items()}
        out, trained = fit_interleaved(configs, data, desc=f"Fig. 2, seed {seed} (interleaved)")
        if runs is not None:
            runs.update(trained)
        for r in out:
            r["seed"] = seed
        fits += out
        first = [r for r in out if r["method"] == reference]
        ref = first[-1]
        for name in models:
            hist = [r for r in out if r["method"] == name]
            last = hist[-1]
            common = min(last["psnr"], ref["psnr"])
            row = {k: last[k] for k in ("method", "params", "steps", "seconds", "cpu_seconds",
                                        "psnr", "ssim", "samples_per_ray", "options")}
            row.update(kind="fig2", seed=seed, common_psnr=common,
                       time_ratio=ref["seconds"] / last["seconds"],
                       cpu_time_ratio=ref["cpu_seconds"] / last["cpu_seconds"],
                       psnr_gap=last["psnr"] - ref["psnr"])
            for key, what in (("seconds", "time_to"), ("cpu_seconds", "cpu_time_to"),
                              ("steps", "steps_to")):
                row[f"{what}_common_psnr"] = time_to_reach(hist, common, key=key)
                row[f"frequency_{what}_common_psnr"] = time_to_reach(first, common, key=key)
            row["cpu_speedup_to_common_psnr"] = (row["frequency_cpu_time_to_common_psnr"]
                                                 / row["cpu_time_to_common_psnr"])
            summaries.append(row)
    return fits + summaries


def fig2_summary(records: list[dict], pair: tuple[str, str] = FIG2_PAIR) -> list[dict]:
    """Fig. 2 over its seeds: per model (``kind="fig2"`` records of :func:`bench_fig2`), the
    mean, standard deviation and range over seeds of the final PSNR, of the training time
    (wall and CPU) and of the ratios to the frequency field (``pair[0]``) at equal steps
    (``cpu_time_ratio``) and to a common PSNR (``cpu_speedup_to_common_psnr``), and the PSNR
    gap to the frequency field with :func:`~nerf_edu.instrument.paired_difference`'s
    ``resolved`` (whether that gap exceeds its spread over seeds)."""
    from nerf_edu.instrument import paired_difference, seed_spread

    rows = [r for r in records if r.get("kind") == "fig2"]
    out = []
    for name in dict.fromkeys(r["method"] for r in rows):
        mine = [r for r in rows if r["method"] == name]
        row = {"method": name, "params": mine[0]["params"], "steps": mine[0]["steps"],
               "seeds": len(mine)}
        for key in ("psnr", "seconds", "cpu_seconds", "time_ratio", "cpu_time_ratio",
                    "cpu_speedup_to_common_psnr", "psnr_gap"):
            values = [{"method": name, key: float(r[key])} for r in mine
                      if isinstance(r[key], (int, float)) and math.isfinite(r[key])]
            if values:
                s = seed_spread(values, key)[0]
                row.update({key: s["mean"], f"{key}_std": s["std"], f"{key}_min": s["min"],
                            f"{key}_max": s["max"]})
        if name != pair[0]:
            gap = paired_difference(rows, name, pair[0])
            row["psnr_gap_resolved"] = gap["resolved"]
        out.append(row)
    return out


#: The committed record of the full-size ``nerf-edu bench grids`` run that Chapter 6 reads.
RECORD = Path(__file__).resolve().parent / "records" / "grids.json"


def fit_scene(fast: bool, scene_size: int | None = None):
    """The built-in ``shapes`` scene the fits train on (32 px in FAST mode, else 64)."""
    return load_dataset(TrainConfig(scene="shapes", scene_size=scene_size or (32 if fast else 64)))


#: Chapter 5's MLP: Chapter 3's positional encoding (6 octaves) and a 64 × 4 MLP, in the
#: network and renderer the grids use (``nerf-edu train --model ngp --field ...``).
MLP_FIELD = {"encoding": {"otype": "Frequency", "n_frequencies": 6},
             "density_mlp": {"width": 64, "depth": 4}}


def bench_voxel_vs_mlp(fast: bool = False, resolutions=None, steps: int | None = None,
                       seeds=(0,), eval_views: int = 1) -> list[dict]:
    """Chapter 5: ``nerf-edu train --model voxel`` at several resolutions against an MLP field
    (:data:`MLP_FIELD`, ``--model ngp`` with the frequency encoding) on the built-in scene:
    the trainer's steps and settings, only the field differs. For each of ``seeds`` (the
    trainer's ``--seed``: initial fields, batches, jitter) the fields train interleaved; each
    evaluation scores ``eval_views`` held-out views. One record per evaluation
    (``kind="fit"``; learning rates :data:`GRID_LR` and :data:`MLP_LR`) plus ``seed``,
    ``resolution``, ``grid_bytes`` (the grid's parameters) and ``seconds_per_step``."""
    data = fit_scene(fast)
    steps = steps or (FAST_STEPS if fast else 500)
    resolutions = resolutions or ((8, 16, 32) if fast else (8, 16, 32, 64, 96))
    # evaluations cost more than the steps at FAST's size: 4 of them there, 8 at full size
    every = max(1, steps // (4 if fast else 8))
    out = []
    for seed in seeds:
        configs = {f"voxel {n}^3": fit_config("voxel", {"encoding": {
            "otype": "VoxelGrid", "resolution": n, "n_features": 4}}, steps=steps, fast=fast,
            lr=GRID_LR, seed=seed, eval_views=eval_views, eval_every=every) for n in resolutions}
        configs["MLP (Chapter 3's encoding)"] = fit_config(
            "ngp", MLP_FIELD, steps=steps, fast=fast, lr=MLP_LR, seed=seed,
            eval_views=eval_views, eval_every=every)
        records, runs = fit_interleaved(configs, data,
                                        desc=f"voxel vs MLP, seed {seed} (interleaved)")
        for name, run in runs.items():
            enc = run.fields["field"].encoding
            hist = [r for r in records if r["method"] == name]
            for r in hist:
                r.update(seed=seed, resolution=getattr(enc, "resolution", None),
                         grid_bytes=enc.memory_bytes() if run.config.model == "voxel" else 0,
                         seconds_per_step=hist[-1]["seconds"] / steps)
        out += records
    return out


def bench_log2t(fast: bool = False, log2_sizes=None, steps: int | None = None, seeds=None,
                eval_views: int = FIT_VIEWS) -> list[dict]:
    """Chapter 6: PSNR against the table size, log2 T in 14…22, for the 8-level hash field
    :data:`HASH_FIELD` at equal steps (``kind="log2t"``, last evaluation of each), once per
    seed in ``seeds`` (default :data:`FIG2_SEEDS`), ``eval_views`` held-out views each."""
    data = fit_scene(fast)
    steps = steps or (FIG2_FAST_STEPS if fast else 400)
    log2_sizes = log2_sizes or (14, 18, 22)
    model, field, options = HASH_FIELD
    out = []
    for seed in FIG2_SEEDS if seeds is None else seeds:
        configs = {f"hash T=2^{log2}": fit_config(
            model, {**field, "encoding": {**field["encoding"], "log2_hashmap_size": log2}},
            steps=steps, fast=fast, eval_every=steps, seed=seed, eval_views=eval_views,
            **{"batch_samples": FAST_SAMPLES if fast else FIT_SAMPLES, **options})
            for log2 in log2_sizes}
        records, runs = fit_interleaved(configs, data, desc=f"log2 T, seed {seed} (interleaved)")
        out += [{**rec, "kind": "log2t", "seed": seed, "log2_hashmap_size": log2,
                 "table_params": runs[rec["method"]].fields["field"].encoding.n_params(),
                 "seconds_per_step": rec["seconds"] / steps}
                for rec, log2 in zip(records, log2_sizes, strict=True)]
    return out


# --------------------------------------------------------------------------------------------
# run / plot
# --------------------------------------------------------------------------------------------


def run(fast: bool = False) -> Report:
    report = Report("grids")
    report.extend(bench_encoding_speed(n_points=2**14 if fast else 2**17,
                                       repeats=2 if fast else 3))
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
    fits = [r for r in report.where(kind="fit") if r.get("seed", 0) == FIG2_SEEDS[0]]
    for name in dict.fromkeys(r["method"] for r in fits):
        rows = [r for r in fits if r["method"] == name]
        axes[3].plot([r["seconds"] for r in rows], [r["psnr"] for r in rows], "o-", ms=3,
                     label=f"{name} ({rows[-1]['params'] / 1e3:.0f}k params)")
    axes[3].set_xlabel("training time [s]")
    axes[3].set_ylabel("held-out PSNR [dB]")
    axes[3].set_title(f"Fig. 2 on the built-in scene (seed {FIG2_SEEDS[0]})")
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
