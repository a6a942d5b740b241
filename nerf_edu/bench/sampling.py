"""Chapter 4's sampler benchmark: does :func:`nerf_edu.render.sample_pdf` draw from its pdf,
how fast is it, and what does hierarchical sampling buy at an equal sample budget.

Three parts, one record each point (``part`` names it):

- ``ks``: the Kolmogorov–Smirnov distance :math:`D_n = \\sup_t |F_n(t) - F(t)|` between the
  samples of R rays and their piecewise-linear CDFs (pooled through the probability integral
  transform :math:`u = F(t)`, uniform when the sampler is right), with its p-value, against the
  number of samples n; for ``sample_pdf``, NeRF's released sampler
  (:func:`nerf_reference_sample_pdf`, weights + 1e-5) and a deliberately wrong sampler (shifted
  by a tenth of a bin) that the test must reject. ``error`` is :math:`D_n`; a correct sampler
  has :math:`D_n \\approx 0.87/\\sqrt n` (the median of Kolmogorov's distribution).
- ``speed``: samples per second of each sampler for a batch of rays, one torch thread (one
  run, so the ratio between them is meaningful).
- ``budget``: PSNR and time at an equal number of samples per ray, coarse-only 192 against
  64 coarse + 128 fine (NeRF's split), trained with :func:`nerf_edu.train.train` on the
  built-in scene.

``nerf-edu bench sampling [--fast]``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch
from scipy import stats

from nerf_edu.bench.encoding import torch_threads
from nerf_edu.instrument import Report, measure, progress, record
from nerf_edu.render.hierarchical import pdf_cdf, sample_pdf

__all__ = [
    "COLUMNS",
    "SAMPLERS",
    "budget_records",
    "ks_records",
    "nerf_reference_sample_pdf",
    "plot",
    "pooled_ks",
    "random_rays",
    "run",
    "shifted_sample_pdf",
    "sizes",
    "speed_records",
]

COLUMNS = ["part", "method", "n", "rays", "error", "pvalue", "psnr", "seconds",
           "samples_per_second", "samples", "steps"]


def sizes(fast: bool) -> dict:
    """The only thing ``--fast`` changes."""
    if fast:
        return {"ks_n": [100, 1000, 10000, 100000], "speed_rays": 1024, "budget_steps": 100,
                "budget_scene_size": 32, "budget_rays": 256}
    return {"ks_n": [100, 1000, 10000, 100000, 1000000], "speed_rays": 4096,
            "budget_steps": 1500, "budget_scene_size": 64, "budget_rays": 1024}


def nerf_reference_sample_pdf(
    bins: torch.Tensor, weights: torch.Tensor, n: int, deterministic: bool = False,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """NeRF's released ``sample_pdf`` (run_nerf_helpers.py), transcribed as the baseline:
    weights + 1e-5, ``linspace(0, 1, n)`` in deterministic mode, unsorted uniform draws
    otherwise, and denominators below 1e-5 replaced by 1. (Kept here, in the benchmark, only to
    be measured against; it is not used by the library.)"""
    weights = weights.detach() + 1e-5
    pdf = weights / torch.sum(weights, -1, keepdim=True)
    cdf = torch.cumsum(pdf, -1)
    cdf = torch.cat([torch.zeros_like(cdf[..., :1]), cdf], -1)
    shape = list(cdf.shape[:-1]) + [n]
    if deterministic:
        u = torch.linspace(0.0, 1.0, n, dtype=cdf.dtype).expand(shape).contiguous()
    else:
        u = torch.rand(shape, generator=generator, dtype=cdf.dtype)
    inds = torch.searchsorted(cdf, u, right=True)
    below = torch.clamp(inds - 1, min=0)
    above = torch.clamp(inds, max=cdf.shape[-1] - 1)
    cdf_g0, cdf_g1 = cdf.gather(-1, below), cdf.gather(-1, above)
    bins_g0, bins_g1 = bins.detach().gather(-1, below), bins.detach().gather(-1, above)
    denom = cdf_g1 - cdf_g0
    denom = torch.where(denom < 1e-5, torch.ones_like(denom), denom)
    t = (u - cdf_g0) / denom
    return bins_g0 + t * (bins_g1 - bins_g0)


def shifted_sample_pdf(bins, weights, n, deterministic=False, generator=None):
    """A wrong sampler for the test to catch: ``sample_pdf`` moved by 1/10 of the mean bin."""
    width = (bins[..., -1:] - bins[..., :1]) / weights.shape[-1]
    return sample_pdf(bins, weights, n, deterministic, generator) + 0.1 * width


SAMPLERS: dict[str, Callable] = {
    "sample_pdf": sample_pdf,
    "nerf_reference": nerf_reference_sample_pdf,
    "shifted (wrong)": shifted_sample_pdf,
}


def random_rays(rays: int, m: int = 64, seed: int = 0, dtype=torch.float64):
    """``rays`` coarse-pass-like rays: uneven bins on [2, 6] and spiky weights, a quarter
    of them zero (empty space). Returns bins (rays, m+1), weights (rays, m)."""
    g = torch.Generator().manual_seed(seed)
    widths = 0.2 + 0.8 * torch.rand(rays, m, generator=g, dtype=torch.float64)
    edges = torch.cat([torch.zeros(rays, 1, dtype=torch.float64), widths.cumsum(-1)], -1)
    bins = 2.0 + 4.0 * edges / edges[:, -1:]
    weights = torch.distributions.Gamma(0.5, 1.0).sample((rays, m)).double()
    weights = weights * (torch.rand(rays, m, generator=g, dtype=torch.float64) > 0.25)
    return bins.to(dtype), weights.to(dtype)


def pooled_ks(t: torch.Tensor, bins: torch.Tensor, weights: torch.Tensor):
    """KS test of samples t (R, n) against each ray's exact piecewise-linear CDF, pooled by the
    probability integral transform: :math:`u = F_r(t)` is U(0, 1) for a correct sampler."""
    cdf = pdf_cdf(weights.double()).numpy()
    b, tt = bins.double().numpy(), t.double().numpy()
    u = np.concatenate([np.interp(tt[r], b[r], cdf[r]) for r in range(tt.shape[0])])
    return stats.kstest(u, "uniform")


def ks_records(ns: Sequence[int], rays: int = 16, seed: int = 0) -> list[dict]:
    bins, weights = random_rays(rays, seed=seed)
    out = []
    for name, sampler in SAMPLERS.items():
        for n in progress(ns, desc=f"KS {name}"):
            per_ray = max(1, n // rays)
            g = torch.Generator().manual_seed(seed + n)
            timing = measure(sampler, bins, weights, per_ray, generator=g, repeats=1, warmup=0)
            ks = pooled_ks(timing.value, bins, weights)
            out.append(record(name, seconds=timing.min, error=float(ks.statistic), part="ks",
                              n=per_ray * rays, rays=rays, pvalue=float(ks.pvalue),
                              samples=per_ray * rays))
    return out


def speed_records(rays: int, ns: Sequence[int] = (64, 128), m: int = 64) -> list[dict]:
    bins, weights = random_rays(rays, m=m, dtype=torch.float32)
    out = []
    for n in ns:
        for name in ("sample_pdf", "nerf_reference"):
            g = torch.Generator().manual_seed(0)
            with torch_threads(1):
                timing = measure(SAMPLERS[name], bins, weights, n, generator=g, repeats=5,
                                 min_seconds=0.2)
            out.append(record(name, seconds=timing.min, part="speed", n=n, rays=rays,
                              samples=rays * n, samples_per_second=rays * n / timing.min))
    return out


def budget_records(
    steps: int, scene_size: int, batch_rays: int = 1024, show_progress: bool = True
) -> list[dict]:
    """Train NeRF on the built-in scene twice at 192 samples per ray: coarse-only 192 and
    64 coarse + 128 fine; one record per evaluation (held-out PSNR, training seconds).
    One torch thread (see :func:`nerf_edu.bench.encoding.torch_threads`)."""
    from nerf_edu.train import TrainConfig, train

    out = []
    for n_coarse, n_fine in ((192, 0), (64, 128)):
        config = TrainConfig(scene_size=scene_size, steps=steps, n_coarse=n_coarse,
                             n_fine=n_fine, batch_rays=batch_rays,
                             eval_every=max(1, steps // 5), device="cpu")
        with torch_threads(1):
            result = train(config, show_progress=show_progress)
        for r in result.history:
            out.append({**r, "part": "budget", "n": n_coarse + n_fine, "steps": r["step"]})
    return out


def run(fast: bool = False, parts: Sequence[str] = ("ks", "speed", "budget")) -> Report:
    cfg = sizes(fast)
    report = Report("sampling")
    if "ks" in parts:
        report.extend(ks_records(cfg["ks_n"]))
    if "speed" in parts:
        report.extend(speed_records(cfg["speed_rays"]))
    if "budget" in parts:
        report.extend(budget_records(cfg["budget_steps"], cfg["budget_scene_size"],
                                     cfg["budget_rays"]))
    ratio = _speed_ratio(report)
    if ratio is not None:
        report.notes.append(f"sample_pdf runs at {ratio:.2f}x the samples/s of NeRF's sampler")
    return report


def _speed_ratio(report: Report) -> float | None:
    ours = [r["samples_per_second"] for r in report.where(part="speed", method="sample_pdf")]
    ref = [r["samples_per_second"] for r in report.where(part="speed", method="nerf_reference")]
    if not ours or not ref:
        return None
    return float(np.exp(np.mean(np.log(ours)) - np.mean(np.log(ref))))


def plot(report: Report, path: str | Path | None = None):
    """KS distance against n (with the 0.87/√n median of a correct sampler), samples/s per
    sampler, and held-out PSNR against training time at the equal sample budget."""
    import matplotlib.pyplot as plt

    parts = [p for p in ("ks", "speed", "budget") if report.where(part=p)]
    fig, axes = plt.subplots(1, len(parts), figsize=(5.5 * len(parts), 4.2), squeeze=False)
    for ax, part in zip(axes[0], parts, strict=True):
        recs = report.where(part=part)
        if part == "ks":
            for name in dict.fromkeys(r["method"] for r in recs):
                pts = sorted((r["n"], r["error"]) for r in recs if r["method"] == name)
                ax.loglog(*zip(*pts, strict=True), marker="o", label=name)
            ns = np.array(sorted({r["n"] for r in recs}), dtype=float)
            ax.loglog(ns, 0.8276 / np.sqrt(ns), "k--", lw=1,
                      label=r"median of $D_n$ if correct, $0.83/\sqrt{n}$")
            ax.set_xlabel("samples n (pooled over rays) [count]")
            ax.set_ylabel(r"KS distance $D_n$ [dimensionless]")
            ax.set_title("sampler vs its pdf (KS)")
        elif part == "speed":
            labels = [f"{r['method']}\nn={r['n']}" for r in recs]
            ax.bar(range(len(recs)), [r["samples_per_second"] for r in recs],
                   color=["C0" if r["method"] == "sample_pdf" else "C1" for r in recs])
            ax.set_xticks(range(len(recs)), labels, fontsize=7)
            ax.set_xlabel("sampler, samples per ray n")
            ax.set_ylabel("samples per second [1/s]")
            ax.set_title(f"speed, {recs[0]['rays']} rays x 64 bins, float32")
        else:
            for name in dict.fromkeys(r["method"] for r in recs):
                pts = sorted((r["seconds"], r["psnr"]) for r in recs if r["method"] == name)
                ax.plot(*zip(*pts, strict=True), marker="o", label=name)
            ax.set_xlabel("training time [s]")
            ax.set_ylabel("held-out PSNR [dB]")
            ax.set_title("equal budget: 192 samples per ray")
        ax.grid(alpha=0.3, which="both")
        if part != "speed":
            ax.legend(fontsize=7)
    fig.suptitle("Hierarchical sampling: inverse-CDF sampler")
    fig.tight_layout()
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=110)
    return fig


