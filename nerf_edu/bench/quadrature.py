"""``nerf-edu bench quadrature``: Chapter 2's measurements.

Studies (the ``study`` field of each record):

- ``convergence``: every rule of :data:`nerf_edu.render.quadrature.RULES` on every analytic
  medium, error against the 30-digit reference vs the number of segments ``n``, with the seconds
  it takes to evaluate the rule (field and compositing) for a batch of ``rays`` rays;
- ``order``: the fitted order beside the theoretical one;
- ``split``: the error split into its optical-depth and colour parts;
- ``stability`` / ``gradient`` / ``stability_demo``: log-space vs the naive cumprod form;
- ``speed``: rays per second of composite (forward, forward+backward), the fused CPU kernel and the
  torch reference, beside the cumprod form and a per-ray Python loop, each against the time of
  moving its minimal bytes at the memory bandwidth measured in the same run (``vs_bound``);
- ``termination``: early ray termination on a scene with an opaque sphere.

``run(fast=True)`` runs the same code with smaller batches.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from nerf_edu import kernels
from nerf_edu.instrument import Report, Stopwatch, fit_order, measure, progress, record
from nerf_edu.render import composite, march, pixel_rays, ray_aabb, stratified_samples
from nerf_edu.render.quadrature import (
    MEDIA,
    RULES,
    THEORETICAL_ORDER,
    error_split,
    evaluate_rule,
    reference_color,
)
from nerf_edu.render.rays import Intrinsics
from nerf_edu.render.sampling import deltas_from_t
from nerf_edu.render.stability import (
    composite_cumprod,
    composite_python_loop,
    gradient_check_records,
    stability_sweep,
)

COLUMNS = ["study", "problem", "method", "n", "samples", "error", "seconds", "order", "theory",
           "dtype", "sigma", "delta", "passed", "rays_per_s", "ratio", "fraction", "vs_bound",
           "vs_proxy", "epsilon", "bound"]

#: segments per ray in the convergence study (the same in fast mode: errors are cheap)
N_SEGMENTS = [2**k for k in range(2, 14)]
#: smallest n in the asymptotic range used to fit the order, per medium
FIT_FROM = {"smooth": 512, "step": 64}


def convergence(fast: bool = False) -> list[dict]:
    """Error (RMS over the batch) and seconds per batch of rays for every rule, medium and n."""
    rays = 64 if fast else 1024
    jitter_rays = 64 if fast else 256
    records = []
    points = [(p, r, n) for p in MEDIA for r in RULES for n in N_SEGMENTS]
    for problem, rule, n in progress(points, desc="quadrature convergence"):
        ref = reference_color(problem)
        batch = jitter_rays if rule == "nerf_jitter" else 1
        est = evaluate_rule(rule, problem, n, rays=batch, seed=n)
        error = float(torch.sqrt(torch.mean((est - ref) ** 2)))
        timing = measure(evaluate_rule, rule, problem, n, rays=rays, repeats=3, warmup=1)
        evals = n + 1 if rule in ("trapezoid", "linear_sigma") else n
        records.append(record(rule, seconds=timing.min, error=error, study="convergence",
                              problem=problem, n=n, rays=rays, samples=rays * evals))
    return records


def orders(records: list[dict]) -> list[dict]:
    """Fitted order p (error ~ n^-p over n >= FIT_FROM) beside THEORETICAL_ORDER."""
    out = []
    for problem, theory in THEORETICAL_ORDER.items():
        for rule, p_theory in theory.items():
            pts = [(r["n"], r["error"]) for r in records if r.get("study") == "convergence"
                   and r["problem"] == problem and r["method"] == rule
                   and r["n"] >= FIT_FROM[problem]]
            p = fit_order([a for a, _ in pts], [b for _, b in pts])
            out.append(record(rule, seconds=0.0, study="order", problem=problem, order=p,
                              theory=p_theory, passed=abs(p - p_theory) <= 0.2))
    return out


def splits(problem: str = "smooth", rules=("nerf_left", "nerf_mid", "linear_sigma")) -> list:
    """The error of Σ c_i (T̂_i - T̂_(i+1)) split into optical-depth and colour parts."""
    out = []
    for rule in rules:
        for n in N_SEGMENTS:
            with Stopwatch() as sw:
                parts = error_split(rule, problem, n)
            out.append(record(rule, seconds=sw.seconds, error=parts["total"], study="split",
                              problem=problem, n=n, color_part=parts["color_part"],
                              depth_part=parts["depth_part"]))
    return out


def stability_demos() -> list[dict]:
    """The naive form's failure modes, one number each (float64 unless said)."""
    out = []
    n = 256
    f64 = torch.float64
    ones = torch.ones(n, 1, dtype=f64)
    # (1) the +1e-10 lifts T above 1 when alpha is tiny: (1 - 1e-12 + 1e-10)^k > 1
    sigma, deltas = torch.full((n,), 1e-12, dtype=f64), torch.ones(n, dtype=f64)
    for form, fn in (("log_space", composite), ("cumprod", composite_cumprod)):
        T = fn(sigma, ones, deltas).transmittance
        out.append(record(form, seconds=0.0, error=float(T.max() - 1).__abs__() if form ==
                          "cumprod" else 0.0, study="stability_demo", case="eps_bias",
                          note="max T - 1 (T must be <= 1)", value=float(T.max() - 1)))
    # (2) float32 tiny optical depths: 1 - exp(-1e-9) rounds to 0, the medium vanishes
    sigma32, deltas32 = torch.full((n,), 1e-9), torch.ones(n)
    exact = -math.expm1(-n * 1e-9)
    for form, fn in (("log_space", composite), ("cumprod", composite_cumprod)):
        op = float(fn(sigma32, torch.ones(n, 1), deltas32).opacity)
        out.append(record(form, seconds=0.0, error=abs(op - exact) / exact,
                          study="stability_demo", case="float32_tiny_tau",
                          note="relative opacity error, 256 samples of tau = 1e-9", value=op))
    # (3) underflow: the first sample at which T is exactly 0 (sigma*delta = 30 per sample)
    for dtype in (torch.float32, f64):
        s, d = torch.full((n,), 30.0, dtype=dtype), torch.ones(n, dtype=dtype)
        for form, fn in (("log_space", composite), ("cumprod", composite_cumprod)):
            T = fn(s, torch.ones(n, 1, dtype=dtype), d).transmittance
            zero = torch.nonzero(T == 0)
            first = int(zero[0]) if len(zero) else None
            exact_first = next(i for i in range(n) if math.exp(-30.0 * i) == 0) \
                if dtype == f64 else None
            out.append(record(form, seconds=0.0, study="stability_demo", case="underflow",
                              dtype=str(dtype)[6:], value=first,
                              note=f"first sample with T == 0 at tau = 30/sample "
                                   f"(exp(-30 i) == 0 in float64 from i = {exact_first})"))
    # (4) NeRF's last delta = 1e10: any density in the last sample hides the background
    t = stratified_samples(2.0, 6.0, 64).to(f64)
    sigma = torch.full((64,), 1e-3, dtype=f64)
    c = torch.full((64, 1), 0.2, dtype=f64)
    true = composite(sigma, c, deltas_from_t(t, 6.0), background=1.0).rgb
    nerf_deltas = torch.cat([t[1:] - t[:-1], torch.tensor([1e10], dtype=f64)])
    nerf = composite_cumprod(sigma, c, nerf_deltas, background=1.0).rgb
    out.append(record("cumprod", seconds=0.0, error=float((nerf - true).abs().max()),
                      study="stability_demo", case="last_delta_1e10",
                      note="colour error from delta_N = 1e10 in fog of sigma = 1e-3 before a "
                           "white background", value=float(nerf[0])))
    return out


def _bandwidth(nbytes: int) -> float:
    """Bytes per second of a tensor copy of ``nbytes`` (counting the read and the write)."""
    src = torch.empty(nbytes // 4, dtype=torch.float32).uniform_()
    dst = torch.empty_like(src)
    timing = measure(dst.copy_, src, repeats=10, warmup=2, min_seconds=0.2)
    return 2 * src.numel() * 4 / timing.min


#: Bytes per sample (float32) that any compositing must move at least. Forward: read σ, δ and
#: the colour (5 floats), write the weight and T (2). Forward+backward adds the backward pass:
#: read σ, δ, colour, weight and T again (7), write ∂L/∂σ and ∂L/∂c (4).
TRAFFIC = {"forward": 4 * 7, "forward+backward": 4 * 18}


def _add_proxy(samples: int) -> float:
    """Seconds of ``torch.add(a, b)`` on tensors of 5 floats per sample: it reads 40 and writes
    20 bytes per sample into a fresh tensor, about what compositing moves forward and backward —
    the yardstick of an ordinary, memory-bound torch operation, measured in this run."""
    a = torch.rand(5 * samples)
    b = torch.rand(5 * samples)
    return measure(torch.add, a, b, repeats=10, warmup=2, min_seconds=0.2).min


def speed(fast: bool = False) -> list[dict]:
    """Rays per second of composite — the fused CPU kernel and the torch reference — beside the
    cumprod form and a per-ray Python loop, and each against two yardsticks measured in the
    same run: ``bound`` = time of a tensor copy into existing memory that moves the bytes of
    :data:`TRAFFIC` (1 would be a kernel that only moves its data once), ``vs_bound`` = time /
    bound; ``proxy`` = a memory-bound torch operation of the same size (:func:`_add_proxy`),
    ``vs_proxy`` = time / proxy."""
    rays = 2**12 if fast else 2**16
    loop_rays = 64 if fast else 256
    out = []
    g = torch.Generator().manual_seed(0)
    forms = [("reference", lambda s, c, d: composite(s, c, d, implementation="reference")),
             ("cumprod", composite_cumprod)]
    if kernels.available():
        forms.insert(0, ("fused", lambda s, c, d: composite(s, c, d, implementation="fused")))
    for n in (64, 256):
        sigma = torch.rand(rays, n, generator=g) * 5
        color = torch.rand(rays, n, 3, generator=g)
        deltas = torch.rand(rays, n, generator=g) * 0.05
        bandwidth = _bandwidth(4 * rays * 5 * n)
        proxy = _add_proxy(rays * n)
        results = {}
        for form, fn in forms:
            fwd = measure(lambda fn=fn, s=sigma, c=color, d=deltas: fn(s, c, d),
                          repeats=5, warmup=1, min_seconds=0.2)
            s_g, c_g = sigma.clone().requires_grad_(), color.clone().requires_grad_()

            def fwd_bwd(fn=fn, s_g=s_g, c_g=c_g, d=deltas):
                s_g.grad = c_g.grad = None
                fn(s_g, c_g, d).rgb.sum().backward()

            both = measure(fwd_bwd, repeats=5, warmup=1, min_seconds=0.2)
            results[form] = (fwd.min, both.min)
        with Stopwatch() as sw:
            composite_python_loop(sigma[:loop_rays], color[:loop_rays], deltas[:loop_rays])
        loop_seconds = sw.seconds * rays / loop_rays
        base = results["reference"][0]
        for form, (fwd_s, both_s) in results.items():
            for mode, sec in (("forward", fwd_s), ("forward+backward", both_s)):
                bound = TRAFFIC[mode] * rays * n / bandwidth
                out.append(record(f"{form} {mode}", seconds=sec, study="speed", n=n, rays=rays,
                                  samples=rays * n, rays_per_s=rays / sec, ratio=sec / base,
                                  bound=bound, vs_bound=sec / bound, proxy=proxy,
                                  vs_proxy=sec / proxy, fraction=bound / sec,
                                  bandwidth_gb_s=bandwidth / 1e9))
        out.append(record("python_loop forward", seconds=loop_seconds, study="speed", n=n,
                          rays=rays, samples=rays * n, rays_per_s=rays / loop_seconds,
                          ratio=loop_seconds / base, bandwidth_gb_s=bandwidth / 1e9,
                          note=f"timed on {loop_rays} rays, scaled to {rays}"))
        for mode in ("forward", "forward+backward"):
            out.append(record(f"bandwidth bound {mode}", study="speed", n=n, rays=rays,
                              seconds=TRAFFIC[mode] * rays * n / bandwidth, samples=rays * n,
                              bandwidth_gb_s=bandwidth / 1e9,
                              note=f"a tensor copy of {TRAFFIC[mode]} B per sample, timed in "
                                   "this run"))
        out.append(record("torch.add proxy", study="speed", n=n, rays=rays, seconds=proxy,
                          samples=rays * n, bandwidth_gb_s=bandwidth / 1e9,
                          note="torch.add of two 5-float-per-sample tensors (60 B per sample), "
                               "into a fresh tensor"))
    return out


def sphere_scene(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """A test scene with an opaque surface: a sphere of radius 0.8 and density 400 with a
    0.01-thick soft edge, coloured by position, inside faint fog (density 0.05).
    ``x`` (..., 3) → ``sigma`` (...), ``color`` (..., 3)."""
    r = torch.linalg.vector_norm(x, dim=-1)
    sigma = 400.0 * torch.sigmoid((0.8 - r) / 0.01) + 0.05
    color = 0.5 + 0.5 * torch.sin(4.0 * x + torch.tensor([0.0, 2.0, 4.0], dtype=x.dtype))
    return sigma, color


def termination(fast: bool = False, epsilons=(1e-1, 1e-2, 1e-3, 1e-4)) -> list[dict]:
    """Early termination on :func:`sphere_scene`: samples evaluated, time, colour error and
    the bound ε·max|c - c_bg|, against compositing every sample."""
    size, n = (24, 128) if fast else (64, 256)
    K = Intrinsics.from_fov(0.8, size, size)
    c2w = torch.eye(4)
    c2w[2, 3] = 2.5
    o, d = pixel_rays(K, c2w)
    o, d = o.reshape(-1, 3), d.reshape(-1, 3)
    near, far, hit = ray_aabb(o, d, [-1.0] * 3, [1.0] * 3)
    o, d, near, far = o[hit], d[hit], near[hit], far[hit]
    t = stratified_samples(near, far, n)
    deltas = deltas_from_t(t, far)
    background = 1.0

    def full():
        sigma, color = sphere_scene(o[:, None] + t[..., None] * d[:, None])
        return composite(sigma, color, deltas, background=background)

    def query(rays, tt):
        return sphere_scene(o[rays, None] + tt[..., None] * d[rays, None])

    reference = measure(full, repeats=3, warmup=1)
    ref_out = reference.value
    _, colors = sphere_scene(o[:, None] + t[..., None] * d[:, None])
    max_dev = float((colors - background).abs().max())
    out = [record("all samples", seconds=reference.min, error=0.0, study="termination",
                  epsilon=0.0, samples=t.numel(), fraction=0.0, bound=0.0, rays=t.shape[0])]
    for eps in epsilons:
        timing = measure(lambda eps=eps: march(query, t, deltas, epsilon=eps, chunk=32,
                                               background=background), repeats=3, warmup=1)
        res = timing.value
        err = float((res.rgb - ref_out.rgb).abs().max())
        out.append(record("early termination", seconds=timing.min, error=err,
                          study="termination", epsilon=eps, samples=res.samples_evaluated,
                          fraction=res.fraction_skipped, bound=eps * max_dev,
                          rays=t.shape[0], ratio=timing.min / reference.min,
                          passed=err <= eps * max_dev))
    return out


def run(fast: bool = False) -> Report:
    report = Report("quadrature")
    conv = convergence(fast)
    report.extend(conv)
    report.extend(orders(conv))
    report.extend(splits())
    report.extend(stability_sweep())
    report.extend(gradient_check_records())
    report.extend(stability_demos())
    report.extend(speed(fast))
    report.extend(termination(fast))
    for r in report.where(study="order"):
        report.notes.append(f"order {r['problem']}/{r['method']}: measured {r['order']:.3f}, "
                            f"theory {r['theory']:g}")
    sweep = report.where(study="stability")
    for form in ("log_space", "cumprod"):
        for dt in ("float16", "float32", "float64"):
            rs = [r for r in sweep if r["method"] == form and r["dtype"] == dt]
            report.notes.append(f"stability sweep {form} {dt}: "
                                f"{sum(r['passed'] for r in rs)}/{len(rs)} passed")
    return report


def sweep_grid(records: list[dict], form: str, dtype: str) -> np.ndarray:
    """The sweep's pass/fail as a (sigma × delta) array of 1/0 for one form and dtype."""
    rs = [r for r in records if r.get("study") == "stability" and r["method"] == form
          and r["dtype"] == dtype]
    sigmas = list(dict.fromkeys(r["sigma"] for r in rs))
    deltas = list(dict.fromkeys(r["delta"] for r in rs))
    grid = np.zeros((len(sigmas), len(deltas)))
    for r in rs:
        grid[sigmas.index(r["sigma"]), deltas.index(r["delta"])] = float(r["passed"])
    return grid, sigmas, deltas


def plot(report: Report, path=None):
    """Convergence per medium, work–precision, the sweep's pass/fail, speed and termination."""
    import matplotlib.pyplot as plt

    recs = report.records
    fig, axes = plt.subplots(2, 4, figsize=(20, 9))
    for ax, problem in zip(axes[0, :3], MEDIA, strict=True):
        for rule in RULES:
            pts = sorted((r["n"], r["error"]) for r in recs if r.get("study") == "convergence"
                         and r["problem"] == problem and r["method"] == rule)
            ax.loglog(*zip(*pts, strict=True), marker="o", ms=3, label=rule)
        ax.set_xlabel("segments per ray N [count]")
        ax.set_ylabel("|error| of pixel colour (RMS) [dimensionless]")
        ax.set_title(f"convergence: {problem}")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    ax = axes[0, 3]
    for rule in RULES:
        pts = sorted((r["seconds"], r["error"]) for r in recs if r.get("study") == "convergence"
                     and r["problem"] == "smooth" and r["method"] == rule)
        ax.loglog(*zip(*pts, strict=True), marker="o", ms=3, label=rule)
    rays = next((r["rays"] for r in recs if r.get("study") == "convergence"), "?")
    ax.set_xlabel(f"seconds for a batch of {rays} rays [s]")
    ax.set_ylabel("|error| (RMS) [dimensionless]")
    ax.set_title("work–precision: smooth")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    # stability sweep: pass/fail grids for float32 (log-space vs cumprod) and float16 log-space
    for ax, (form, dt) in zip(axes[1, :2], [("log_space", "float32"), ("cumprod", "float32")],
                              strict=True):
        grid, sigmas, deltas = sweep_grid(recs, form, dt)
        ax.imshow(grid, cmap="RdYlGn", vmin=0, vmax=1, aspect="auto")
        ax.set_xticks(range(len(deltas)), [f"{d:g}" for d in deltas])
        ax.set_yticks(range(len(sigmas)), [f"{s:g}" for s in sigmas])
        ax.set_xlabel("δ (segment length) [length units]")
        ax.set_ylabel("σ (density) [1/length units]")
        ax.set_title(f"sweep {form} {dt}: green = pass")
    ax = axes[1, 2]
    speed_recs = [r for r in recs if r.get("study") == "speed" and r.get("rays_per_s")]
    labels = [f"{r['method']}\nN={r['n']}" for r in speed_recs]
    ax.barh(range(len(speed_recs)), [r["rays_per_s"] for r in speed_recs])
    ax.set_yticks(range(len(speed_recs)), labels, fontsize=6)
    ax.set_xscale("log")
    ax.set_xlabel("rays per second (CPU) [1/s]")
    ax.set_ylabel("method, samples per ray N")
    ax.set_title("compositing speed")
    ax = axes[1, 3]
    term = sorted((r["epsilon"], r["error"], r["bound"], r["fraction"]) for r in recs
                  if r.get("study") == "termination" and r["epsilon"] > 0)
    eps = [x[0] for x in term]
    ax.loglog(eps, [max(x[1], 1e-17) for x in term], "o-", label="colour error (max)")
    ax.loglog(eps, [x[2] for x in term], "k--", label="bound ε·max|c - c_bg|")
    ax.set_xlabel("termination threshold ε [dimensionless]")
    ax.set_ylabel("max |colour error| [dimensionless]")
    ax.set_title("early termination (skipped: " +
                 ", ".join(f"{x[3]:.0%}" for x in term) + ")", fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.suptitle("Chapter 2: quadrature of the volume rendering equation")
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=100)
    return fig
