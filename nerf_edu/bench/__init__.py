"""Benchmarks behind ``nerf-edu bench TOPIC``.

Each topic is a module ``nerf_edu.bench.<topic>`` with

- ``run(fast: bool = False) -> nerf_edu.instrument.Report`` — measure and return the records;
- ``plot(report, path) -> matplotlib.figure.Figure`` — the matching PNG;
- ``COLUMNS`` — the columns of the printed table.

Notebooks call the same ``run``/``plot``, so the book and the CLI show one measurement.
"""

from __future__ import annotations

import importlib
from types import ModuleType

#: topic -> one-line description; the module is nerf_edu.bench.<topic>.
TOPICS: dict[str, str] = {
    "ode": "Chapter 1: closed forms vs scipy solvers vs Monte Carlo, smooth/stiff/piecewise",
    "quadrature": "Chapter 2: quadrature rules, stability, speed, early termination",
    "encoding": "Chapter 3: spectral bias: 1D/2D fits with no encoding and with L = 2..10",
    "sampling": "Chapter 4: sample_pdf vs its pdf (KS test), its samples/s, NeRF's sampler",
    "fox": "Chapters 4-6: ngp and nerf on the real fox capture, time budget, PSNR vs seconds",
    "grids": "Chapters 5-6: hash encodings (fused vs torch) samples/s, collisions, memory, Fig. 2",
    "skip": "Chapter 6: occupancy grid and early termination: samples/ray, s/step, PSNR, misses",
    "avatar": "Chapter 7: nearest triangle vs brute force, mesh-distance skip, PSNR vs time",
    "track": "Chapter 8: the face tracker against a rendered video's true meshes, and the "
             "avatar on the real video",
    "viewer": "The live viewer: a training's steps/s with the viewer open in headless "
              "Chromium, at rest and while the camera moves",
    "poses": "Your own capture: COLMAP poses of the fox's photos against the shipped ones, "
             "and ngp trained on both",
}


def load(topic: str) -> ModuleType:
    """The benchmark module for ``topic``; a clear error lists the available topics."""
    if topic not in TOPICS:
        raise KeyError(
            f"unknown bench topic '{topic}'; available: {', '.join(sorted(TOPICS))}"
        )
    return importlib.import_module(f"{__name__}.{topic}")
