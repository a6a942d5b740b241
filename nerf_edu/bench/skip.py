"""``nerf-edu bench skip`` — Chapter 6: what leaving out empty space and occluded samples saves.

Two switches: the occupancy grid (samples only in occupied cells) and early ray termination
(ε = 1e−4: samples behind :math:`T < ε` dropped). Records:

- ``kind="train"``: an NGP field trained by the trainer (``nerf-edu train --model ngp``'s
  settings) on the built-in scene with both skips and with none, at equal steps, interleaved:
  seconds per step, samples evaluated per ray, held-out PSNR;
- ``kind="render"``: the model trained with both skips, rendered on held-out views with each
  combination of switches (the grid: :data:`RENDER_GRID_UPDATES` full updates of the trained
  field's density): samples evaluated per ray (field queries, including the density
  queries of the termination pass), seconds, PSNR, and the PSNR difference to rendering with
  no skip at all (the exact fixed-step quadrature of the same field);
- ``kind="grid"``: render-time grids from 1, 4 and 16 full updates: their build time, the
  fraction of the cells that matter they leave unmarked and of the σ > 0 points inside those,
  and the held-out PSNR rendered through each.
"""

from __future__ import annotations

import torch

from nerf_edu.bench.grids import (
    FAST_STEPS,
    HASH_FIELD,
    fit_config,
    fit_interleaved,
    fit_scene,
    render_view,
)
from nerf_edu.instrument import Report, Stopwatch, record
from nerf_edu.render.occupancy import OccupancyGrid, grid_coverage
from nerf_edu.run.metrics import psnr
from nerf_edu.train.models import GridModel

__all__ = ["COLUMNS", "SWITCHES", "plot", "run"]

COLUMNS = ["method", "kind", "grid", "termination", "samples", "seconds", "seconds_per_step",
           "psnr", "psnr_loss", "steps", "missed_cells", "missed_points"]

#: Full updates of the render-time occupancy grid (each evaluates every cell at a random point).
RENDER_GRID_UPDATES = 16
#: name -> (occupancy grid on, early termination epsilon)
SWITCHES = {"no skip": (False, 0.0), "occupancy grid": (True, 0.0),
            "early termination": (False, 1e-4), "both": (True, 1e-4)}


def run(fast: bool = False) -> Report:
    report = Report("skip")
    data = fit_scene(fast)
    steps = FAST_STEPS if fast else 400
    model, field, options = HASH_FIELD
    # the trainer with both skips and with none (`nerf-edu train --model ngp --epsilon 1e-4`
    # against `--no-occupancy`), interleaved: their seconds per step measured in one run
    configs = {f"train {name}": fit_config(model, field, steps=steps, fast=fast,
                                           eval_every=steps, occupancy=use_grid, epsilon=eps,
                                           **options)
               for name, (use_grid, eps) in SWITCHES.items() if name in ("both", "no skip")}
    out, runs = fit_interleaved(configs, data, desc="train with and without skipping")
    for last in out:
        use_grid, eps = runs[last["method"]].config.occupancy, runs[last["method"]].config.epsilon
        report.add({**last, "kind": "train", "grid": use_grid, "termination": eps,
                    "seconds_per_step": last["seconds"] / steps})
    # the model trained with both skips, rendered with every combination of switches, at the
    # trainer's step size
    trained = runs["train both"]
    field = trained.fields["field"]
    step_size = GridModel.step_size(trained.config, trained.fields)
    # the grid from 16 updates of every cell, each at a fresh random point per cell: one update
    # samples a single point per cell and misses thin occupied parts (see kind="grid")
    grid = OccupancyGrid(data.aabb, resolution=32, warmup_steps=RENDER_GRID_UPDATES)
    generator = torch.Generator().manual_seed(0)
    for k in range(RENDER_GRID_UPDATES):
        grid.update(k, field.density, step_size, generator=generator)
    views = min(2 if fast else 4, len(data.val))
    report.extend(_grid_updates(field, data, step_size, views))
    rows = []
    for name, (use_grid, eps) in SWITCHES.items():
        total, scores = 0, []
        with Stopwatch() as sw:
            for v in range(views):
                o, d = data.val.rays(v)
                rgb, n = render_view(field, o, d, data.aabb, step_size=step_size,
                                     grid=grid if use_grid else None, epsilon=eps,
                                     background=data.background)
                total += n
                scores.append(psnr(rgb, data.val.images[v]))
        rays = views * data.val.images.shape[1] * data.val.images.shape[2]
        rows.append(record(name, seconds=sw.seconds, kind="render", grid=use_grid,
                           termination=eps, samples=total / rays, psnr=sum(scores) / views,
                           views=views, fraction_occupied=grid.fraction_occupied()))
    base = rows[0]
    for r in rows:
        r["psnr_loss"] = base["psnr"] - r["psnr"]
        r["speedup"] = base["seconds"] / r["seconds"]
        r["sample_ratio"] = base["samples"] / r["samples"]
    report.extend(rows)
    return report


def _grid_updates(field, data, step_size: float, views: int) -> list[dict]:
    """``kind="grid"``: render-time grids built from 1, 4 and :data:`RENDER_GRID_UPDATES` full
    updates of the trained field (each update: one random point per cell): what building one
    costs (seconds), how many of the cells that matter it leaves unmarked and how many of the
    points with σ > 0 fall in them (:func:`~nerf_edu.render.occupancy.grid_coverage`, 32 points
    per cell), and what that does to the held-out views (grid on, no termination)."""
    out = []
    for updates in (1, 4, RENDER_GRID_UPDATES):
        grid = OccupancyGrid(data.aabb, resolution=32, warmup_steps=updates)
        generator = torch.Generator().manual_seed(0)
        with Stopwatch() as build:
            for k in range(updates):
                grid.update(k, field.density, step_size, generator=generator)
        coverage = grid_coverage(grid, field.density, step_size,
                                 generator=torch.Generator().manual_seed(1))
        scores = []
        for v in range(views):
            o, d = data.val.rays(v)
            rgb, _ = render_view(field, o, d, data.aabb, step_size=step_size, grid=grid,
                                 epsilon=0.0, background=data.background)
            scores.append(psnr(rgb, data.val.images[v]))
        out.append(record(f"grid from {updates} update(s)", seconds=build.seconds, kind="grid",
                          updates=updates, psnr=sum(scores) / views,
                          fraction_occupied=grid.fraction_occupied(), **coverage))
    return out


def plot(report: Report, path=None):
    """Samples per ray and seconds per switch (render), and the training comparison."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    rows = report.where(kind="render")
    names = [r["method"] for r in rows]
    axes[0].bar(names, [r["samples"] for r in rows], color="tab:blue")
    axes[0].set_ylabel("field evaluations per ray [count]")
    axes[0].set_title("samples evaluated (held-out views)")
    axes[1].bar(names, [r["seconds"] for r in rows], color="tab:orange")
    axes[1].set_ylabel("render time [s]")
    axes[1].set_title("time to render the views; PSNR on top")
    for i, r in enumerate(rows):
        axes[1].text(i, r["seconds"], f"{r['psnr']:.2f} dB", ha="center", va="bottom",
                     fontsize=8)
    train = report.where(kind="train")
    axes[2].bar([r["method"] for r in train], [r["seconds_per_step"] for r in train],
                color="tab:green")
    for i, r in enumerate(train):
        axes[2].text(i, r["seconds_per_step"], f"{r['psnr']:.2f} dB\n{r['samples']:.0f}/ray",
                     ha="center", va="bottom", fontsize=8)
    axes[2].set_ylabel("seconds per training step [s]")
    axes[1].set_ylim(0, 1.2 * max(r["seconds"] for r in rows))
    axes[2].set_ylim(0, 1.3 * max(r["seconds_per_step"] for r in train))
    axes[2].set_title("training with and without skipping")
    for ax in axes[:2]:
        ax.set_xlabel("skip switches at render")
    axes[2].set_xlabel("training run")
    for ax in axes:
        ax.tick_params(axis="x", labelsize=8)
        ax.grid(True, axis="y", alpha=0.3)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=110)
    return fig
