"""``nerf-edu bench fox``: the real fox capture (instant-ngp's handheld scene) trained by the
trainer on the CPU under a time budget — held-out PSNR against seconds, ``--model ngp`` beside
``--model nerf``.

It reads ``../shared/data/fox`` (or ``$NERF_EDU_FOX``), which lists 67 frames of which 50 have
images: the loader warns once and goes on with those 50, split by a deterministic every-8th
holdout. Each model trains for the same number of seconds with the trainer's defaults for a
capture with ``aabb_scale`` > 1 (for ngp: a samples budget per step and a cap on samples per
ray, so the first steps, before the occupancy grid has pruned, stay cheap), evaluating two
validation views at a reduced size along the way; then every test view is rendered at full
size, as ``nerf-edu eval`` does.

Records: ``kind="curve"`` — one per periodic evaluation (``elapsed_seconds``: wall time of
training and evaluations so far, ``seconds``: of the training steps only, ``psnr`` on the
validation views, ``batch_rays``, ``samples`` per step, ``fraction_occupied``); ``kind="test"``
— the final held-out PSNR and SSIM on the test split, with the evaluation's seconds.

The ngp run at full size is the command line's::

    nerf-edu train --data ../shared/data/fox --model ngp --downscale 8 --max-seconds 600
    nerf-edu eval RUN
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

from nerf_edu.instrument import Report

__all__ = ["COLUMNS", "MODELS", "fox_path", "plot", "run", "sizes"]

#: The models compared, in one run on the same loaded data, one after the other.
MODELS = ("ngp", "nerf")

COLUMNS = ["method", "kind", "step", "elapsed_seconds", "seconds", "psnr", "ssim", "batch_rays",
           "samples", "fraction_occupied", "eval_seconds", "views"]


def sizes(fast: bool) -> dict:
    """The only thing ``--fast`` changes: image size, seconds per model, evaluation period."""
    if fast:
        return {"downscale": 32, "max_seconds": 45.0, "eval_every": 40}
    return {"downscale": 8, "max_seconds": 600.0, "eval_every": 100}


def fox_path() -> Path:
    default = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "fox"
    return Path(os.environ.get("NERF_EDU_FOX", default))


def run(fast: bool = False, models=MODELS) -> Report:
    from nerf_edu.data import DatasetWarning, load_transforms
    from nerf_edu.train import TrainConfig, evaluate, train

    report = Report("fox")
    root = fox_path()
    if not (root / "transforms.json").is_file():
        report.notes.append(f"fox capture not found at {root}; nothing measured")
        return report
    size = sizes(fast)
    background = "black"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", DatasetWarning)
        data = load_transforms(root, downscale=size["downscale"], background=background)
    report.notes.extend(str(w.message) for w in caught if issubclass(w.category, DatasetWarning))
    report.notes.append(data.summary())
    for model in models:
        config = TrainConfig(data=str(root), model=model, downscale=size["downscale"],
                             steps=10**9, max_seconds=size["max_seconds"],
                             eval_every=size["eval_every"], background=background, device="cpu")
        result = train(config, dataset=data, show_progress=False)
        report.extend(dict(r, kind="curve", model=model) for r in result.history)
        test = evaluate(result.fields, data.test, data.aabb, config, background=data.background)
        report.extend([dict(method=config.method, kind="test", model=model, psnr=test["psnr"],
                            ssim=test["ssim"], views=test["views"],
                            eval_seconds=test["seconds"], seconds=result.train_seconds,
                            step=result.final["step"],
                            elapsed_seconds=result.final["elapsed_seconds"])])
        report.notes.append(f"{model}: test PSNR {test['psnr']:.2f} dB, SSIM {test['ssim']:.3f} "
                            f"on {test['views']} views after {result.final['step']} steps in "
                            f"{result.final['elapsed_seconds']:.0f} s (test render "
                            f"{test['seconds']:.0f} s)")
    return report


def plot(report: Report, path: str | Path | None = None):
    """Held-out PSNR against the seconds spent (training and periodic evaluations); the final
    test-split PSNR of each model as a marker at its end."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    curve = report.where(kind="curve")
    for model in dict.fromkeys(r["model"] for r in curve):
        rows = [r for r in curve if r["model"] == model]
        ax.plot([r["elapsed_seconds"] for r in rows], [r["psnr"] for r in rows], "o-", ms=3,
                label=rows[-1]["method"])
    ax.set_xlabel("seconds (training + periodic evaluations) [s]")
    ax.set_ylabel("held-out PSNR [dB] (2 validation views)")
    ax.set_title("fox capture on the CPU: PSNR against time")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    for r in report.where(kind="test"):
        ax.plot([r["elapsed_seconds"]], [r["psnr"]], "k*", ms=10)
        ax.annotate(f"{r['model']}: test {r['psnr']:.1f} dB", (r["elapsed_seconds"], r["psnr"]),
                    textcoords="offset points", xytext=(-90, 6), fontsize=8)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=110)
    return fig
