"""Chapter 3's spectral-bias benchmark: fit a 1D signal and a 2D image with a small MLP, without
an encoding and with the frequency encoding γ at L ∈ {2, 4, 6, 8, 10} in three variants.

The variants (see :class:`nerf_edu.fields.FrequencyEncoding`):

- ``paper``: frequencies :math:`2^k\\pi`, k < L (NeRF's eq. 4);
- ``official``: :math:`2^k`, k < L, no π (NeRF's released code);
- ``seed``: :math:`2^j`, j < 2L, no π, alternating sin/cos (the seed lecture's formula).

Both signals live on [−1, 1]^D and are sampled on a regular grid; the network is trained on every
other grid point and evaluated on the points between them (the held-out PSNR measures
interpolation, which is what novel views need), as in {cite}`tancik2020`. Each record is one
evaluation during one fit: ``signal``, ``method``, ``L``, ``steps``, ``seconds`` (training time
so far, evaluations excluded), ``psnr`` (held out), ``psnr_train``, ``params``, ``samples``
(training points).

``nerf-edu bench encoding [--fast]``; ``--fast`` trains fewer steps on a smaller image.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from nerf_edu.fields import MLP, FrequencyEncoding, make_encoding
from nerf_edu.instrument import Report, Stopwatch, progress, record

__all__ = [
    "COLUMNS",
    "LEVELS",
    "VARIANTS",
    "FitResult",
    "Signal",
    "encoding_config",
    "final",
    "fit",
    "image_signal",
    "nyquist_level",
    "plot",
    "plot_fits",
    "procedural_image",
    "psnr",
    "run",
    "signal_1d",
    "sizes",
    "torch_threads",
    "train_spacing",
]

COLUMNS = ["signal", "method", "L", "steps", "seconds", "psnr", "psnr_train", "params", "samples"]

#: method name → the encoding's variant and scale (``none`` is the identity).
VARIANTS: dict[str, dict[str, Any]] = {
    "paper": {"variant": "nerf", "scale": math.pi},
    "official": {"variant": "nerf", "scale": 1.0},
    "seed": {"variant": "seed", "scale": 1.0},
}
LEVELS = (2, 4, 6, 8, 10)


def sizes(fast: bool) -> dict[str, int]:
    """The only thing ``--fast`` changes: steps, image side, 1D grid points."""
    if fast:
        return {"steps": 200, "image_size": 64, "n_1d": 512, "eval_every": 25}
    return {"steps": 2000, "image_size": 128, "n_1d": 1024, "eval_every": 100}


def psnr(prediction: torch.Tensor, target: torch.Tensor) -> float:
    r"""Peak signal-to-noise ratio for signals in [0, 1]:
    :math:`\mathrm{PSNR} = -10\log_{10}\mathrm{MSE}` (dB).

    >>> round(psnr(torch.full((4,), 0.5), torch.full((4,), 0.6)), 3)
    20.0
    """
    mse = torch.mean((prediction.double() - target.double()) ** 2).item()
    return math.inf if mse == 0 else -10.0 * math.log10(mse)


@contextlib.contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run the block with ``n`` torch threads, then restore the previous number. The fits use
    one thread: on a shared 2-core machine small matrix products run *20× slower* with two
    threads contending than with one (measured 66 ms vs 3.7 ms per step of a 3×128 MLP on 256
    points while other jobs ran)."""
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


@dataclass(frozen=True)
class Signal:
    """A sampled signal on [−1, 1]^D: the full grid ``coords`` (..., D) with ``values``
    (..., C) in [0, 1], and the boolean ``train`` mask (every other grid point)."""

    name: str
    coords: torch.Tensor
    values: torch.Tensor
    train: torch.Tensor


def _grid_1d(n: int) -> torch.Tensor:
    return -1.0 + 2.0 * (torch.arange(n, dtype=torch.float64) + 0.5) / n


def signal_1d(n: int = 1024) -> Signal:
    r"""A 1D signal with energy up to the training grid's Nyquist limit:

    .. math:: f(x) = \tfrac12 + \tfrac{1}{2\cdot 6}\sum_{j=1}^{6}\sin(\pi\nu_j x + \phi_j),
              \quad \nu = (1, 3, 7, 15, 31, 0.1\,n).

    With n grid points the training grid (every other point) has spacing Δ = 4/n, i.e. a
    Nyquist frequency π/Δ = πn/4 rad per unit; the fastest term, πν_6 = 0.1πn, is 0.4 of it.
    """
    if n < 64 or n % 2:
        raise ValueError(f"signal_1d: n must be an even int >= 64, got {n!r}")
    x = _grid_1d(n)
    nus = [1.0, 3.0, 7.0, 15.0, 31.0, 0.1 * n]
    phases = [0.3, 1.1, 2.0, 0.7, 2.9, 1.6]
    f = 0.5 + sum(torch.sin(math.pi * nu * x + ph) for nu, ph in zip(nus, phases, strict=True)) / 12
    train = torch.arange(n) % 2 == 0
    return Signal("1d", x[:, None], f[:, None], train)


def procedural_image(size: int = 128) -> np.ndarray:
    """An RGB test image in [0, 1] with detail at every scale, defined on [−1, 1]² and sampled
    at ``size × size`` pixel centres: a smooth colour gradient, a zone plate
    cos(α r²) (local frequency 2αr rising to 0.8 of the training grid's Nyquist frequency at
    the disc's rim), a checkerboard of cells 1/4 unit wide and a hard-edged triangle.
    """
    if size < 32:
        raise ValueError(f"procedural_image: size must be >= 32, got {size!r}")
    c = -1.0 + 2.0 * (np.arange(size) + 0.5) / size
    y, x = np.meshgrid(-c, c, indexing="ij")  # row 0 at the top (y = +1)
    img = np.stack([0.55 + 0.35 * x, 0.45 + 0.3 * y, 0.5 - 0.2 * x * y], axis=-1)
    # zone plate centred at (-0.4, 0.35), radius 0.55
    r2 = (x + 0.4) ** 2 + (y - 0.35) ** 2
    radius = 0.55
    nyquist = math.pi * size / 4  # rad per unit on the training grid (spacing 4/size)
    alpha = 0.8 * nyquist / (2 * radius)
    disc = r2 < radius**2
    zone = 0.5 + 0.5 * np.cos(alpha * r2)
    img[disc] = (zone[disc, None] * np.array([0.95, 0.9, 0.3])
                 + (1 - zone[disc, None]) * np.array([0.1, 0.15, 0.4]))
    # checkerboard in the lower right
    box = (x > 0.15) & (x < 0.85) & (y < -0.15) & (y > -0.85)
    cells = (np.floor((x + 1) * 4) + np.floor((y + 1) * 4)) % 2
    img[box] = np.where(cells[box, None] == 1, [0.9, 0.25, 0.2], [0.15, 0.5, 0.2])
    # triangle in the upper right
    tri = (y > 0.15) & (y < 0.85) & (np.abs(x - 0.5) < (0.85 - y) * 0.45)
    img[tri] = [0.2, 0.3, 0.85]
    return np.clip(img, 0.0, 1.0)


def image_signal(size: int = 128) -> Signal:
    """:func:`procedural_image` as a :class:`Signal` (coords (H, W, 2) as (x, y), values
    (H, W, 3)); pixels with both indices even are the training set (a quarter of them)."""
    img = torch.from_numpy(procedural_image(size))
    c = _grid_1d(size)
    yy, xx = torch.meshgrid(-c, c, indexing="ij")
    coords = torch.stack([xx, yy], dim=-1)
    idx = torch.arange(size)
    train = (idx[:, None] % 2 == 0) & (idx[None, :] % 2 == 0)
    return Signal("2d", coords, img, train)


def encoding_config(method: str, L: int) -> dict[str, Any] | None:
    """The encoding dict of a benchmark method (``None`` = no encoding).

    >>> encoding_config("official", 4)["scale"], encoding_config("none", 0)
    (1.0, None)
    """
    if method == "none":
        return None
    if method not in VARIANTS:
        raise ValueError(f"unknown method {method!r}; use 'none' or one of {sorted(VARIANTS)}")
    return {"otype": "Frequency", "n_frequencies": L, "include_input": True, **VARIANTS[method]}


@dataclass
class FitResult:
    records: list[dict]
    prediction: np.ndarray  # on the full grid, shape of signal.values


def fit(
    signal: Signal,
    method: str = "paper",
    L: int = 10,
    *,
    steps: int = 1000,
    eval_every: int = 100,
    width: int = 128,
    depth: int = 3,
    lr: float = 2e-3,
    seed: int = 0,
) -> FitResult:
    """Fit ``signal`` with ``MLP(γ(x))`` by full-batch Adam on the MSE; evaluate every
    ``eval_every`` steps (and at step 0 and the end). The network's output goes through a
    sigmoid so that every variant predicts in [0, 1]."""
    torch.manual_seed(seed)
    dim, channels = signal.coords.shape[-1], signal.values.shape[-1]
    encoding = make_encoding(encoding_config(method, L), in_dim=dim)
    model = MLP(encoding.out_dim, channels, width=width, depth=depth, out_activation="sigmoid")
    coords = signal.coords.reshape(-1, dim).float()
    values = signal.values.reshape(-1, channels).float()
    mask = signal.train.reshape(-1)
    x_train, y_train = encoding(coords[mask]), values[mask]
    x_all = encoding(coords)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    n_params = sum(p.numel() for p in model.parameters())
    records: list[dict] = []
    seconds = 0.0

    def evaluate(step: int) -> None:
        with torch.no_grad():
            pred = model(x_all)
        records.append(record(
            method, seconds=seconds, signal=signal.name, L=L if method != "none" else 0,
            steps=step, psnr=psnr(pred[~mask], values[~mask]),
            psnr_train=psnr(pred[mask], values[mask]), params=n_params, samples=int(mask.sum()),
        ))

    evaluate(0)
    for step in range(1, steps + 1):
        with Stopwatch() as sw:
            opt.zero_grad(set_to_none=True)
            loss = torch.mean((model(x_train) - y_train) ** 2)
            loss.backward()
            opt.step()
        seconds += sw.seconds
        if step % eval_every == 0 or step == steps:
            evaluate(step)
    with torch.no_grad():
        prediction = model(x_all).reshape(signal.values.shape).numpy()
    return FitResult(records, prediction)


def run(
    fast: bool = False,
    predictions: dict | None = None,
    methods: Sequence[str] = ("none", "paper", "official", "seed"),
    levels: Sequence[int] = LEVELS,
) -> Report:
    """Every method × L on the 1D signal and the 2D image. If ``predictions`` is a dict, the
    final prediction of each fit is stored in it under ``(signal, method, L)``."""
    cfg = sizes(fast)
    signals = [signal_1d(cfg["n_1d"]), image_signal(cfg["image_size"])]
    runs = [(m, 0) for m in methods if m == "none"]
    runs += [(m, L) for m in methods if m != "none" for L in levels]
    report = Report("encoding")
    report.machine["torch_threads"] = 1
    for signal in signals:
        for method, L in progress(runs, desc=f"encoding {signal.name}"):
            with torch_threads(1):
                result = fit(signal, method, L, steps=cfg["steps"], eval_every=cfg["eval_every"])
            report.extend(result.records)
            if predictions is not None:
                predictions[(signal.name, method, L)] = result.prediction
    report.notes.append(
        f"MLP 3x128 ReLU + sigmoid, Adam lr 2e-3, full batch, {cfg['steps']} steps; "
        f"image {cfg['image_size']}^2, 1D grid {cfg['n_1d']}; psnr on held-out grid points"
    )
    return report


def final(report: Report | Sequence[Mapping[str, Any]]) -> list[dict]:
    """The last evaluation of each (signal, method, L) fit."""
    records = report.records if isinstance(report, Report) else list(report)
    last: dict[tuple, dict] = {}
    for r in records:
        key = (r["signal"], r["method"], r["L"])
        if key not in last or r["steps"] >= last[key]["steps"]:
            last[key] = r
    return list(last.values())


_LABELS = {"none": "no encoding", "paper": r"paper $2^k\pi$", "official": r"official $2^k$",
           "seed": r"seed $2^j$, $j<2L$"}


def nyquist_level(spacing: float, method: str, levels: Sequence[int] = LEVELS) -> int:
    r"""The largest L in ``levels`` whose highest frequency stays at or below the Nyquist
    frequency :math:`\pi/\Delta` (rad per unit) of training samples ``spacing`` Δ apart:
    :math:`2^{L-1}\pi \le \pi/\Delta` (paper), :math:`2^{L-1} \le \pi/\Delta` (official),
    :math:`2^{2L-1} \le \pi/\Delta` (seed). Above it the encoding holds frequencies that the
    training samples cannot constrain, and the fit is free to alias between them.

    >>> nyquist_level(1 / 128, "paper"), nyquist_level(1 / 128, "seed")
    (8, 4)
    """
    if method not in VARIANTS:
        raise ValueError(f"nyquist_level: method must be one of {sorted(VARIANTS)}, got {method!r}")
    if not spacing > 0:
        raise ValueError(f"nyquist_level: spacing must be > 0, got {spacing!r}")
    limit = math.pi / spacing * (1 + 1e-12)
    ok = [L for L in levels if FrequencyEncoding(L, **VARIANTS[method]).max_frequency <= limit]
    return max(ok) if ok else min(levels)


def train_spacing(signal: Signal) -> float:
    """Distance between neighbouring training points (every other grid point of [−1, 1])."""
    n = signal.train.shape[0]
    return 4.0 / n


_PANELS = (("steps", "psnr_train", "training-set PSNR vs steps"),
           ("steps", "psnr", "held-out PSNR vs steps"),
           ("seconds", "psnr", "held-out PSNR vs wall-clock time"))


def plot(report: Report, path: str | Path | None = None):
    """Rows: the 1D signal and the 2D image. Columns: training-set PSNR against steps (spectral
    bias: how fast the network can fit at all), held-out PSNR against steps and against
    seconds, for no encoding and the paper variant at each L; and the final PSNR (held out:
    solid, training set: dotted) against L for every variant."""
    import matplotlib.pyplot as plt

    signals = list(dict.fromkeys(r["signal"] for r in report.records))
    fig, axes = plt.subplots(len(signals), 4, figsize=(20, 4.2 * len(signals)), squeeze=False)
    cmap = plt.get_cmap("viridis")
    levels = sorted({r["L"] for r in report.records if r["method"] != "none"})
    curves = [("none", 0, "k")] + [
        ("paper", L, cmap(i / max(1, len(levels) - 1))) for i, L in enumerate(levels)
    ]
    for row, name in zip(axes, signals, strict=True):
        for ax, (x, y, title) in zip(row[:3], _PANELS, strict=True):
            for method, L, color in curves:
                pts = [(r[x], r[y]) for r in report.where(signal=name, method=method, L=L)]
                if pts:
                    xs, ys = zip(*sorted(pts), strict=True)
                    label = "no encoding" if method == "none" else f"paper, L={L}"
                    ax.plot(xs, ys, color=color, lw=1.3, label=label)
            ax.set_xlabel("training steps [count]" if x == "steps" else "training time [s]")
            ax.set_ylabel(("training-set" if y == "psnr_train" else "held-out") + " PSNR [dB]")
            ax.set_title(f"{name}: {title}", fontsize=10)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
        ax = row[3]
        last = [r for r in final(report) if r["signal"] == name]
        for i, method in enumerate(dict.fromkeys(r["method"] for r in last)):
            pts = sorted(
                (r["L"], r["psnr"], r["psnr_train"]) for r in last if r["method"] == method
            )
            if method == "none":
                ax.axhline(pts[0][1], color="k", ls="--", lw=1, label="no encoding (held out)")
                continue
            ls, held, trained = zip(*pts, strict=True)
            color = f"C{i}"
            ax.plot(ls, held, marker="o", color=color, label=_LABELS.get(method, method))
            ax.plot(ls, trained, ls=":", color=color, lw=1)
        ax.set_xlabel("number of frequencies L [count]")
        ax.set_ylabel("final PSNR [dB] (dotted: training set)")
        ax.set_title(f"{name}: final PSNR vs L", fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle("Spectral bias: an MLP with and without positional encoding")
    fig.tight_layout()
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=110)
    return fig


def plot_fits(
    signal: Signal,
    predictions: Mapping[tuple, np.ndarray],
    keys: Sequence[tuple[str, int]],
    path: str | Path | None = None,
):
    """The target and the final fits ``keys`` = [(method, L), ...] side by side: images for
    the 2D signal, curves (with a zoom on the finest detail) for the 1D one."""
    import matplotlib.pyplot as plt

    if signal.name == "2d":
        fig, axes = plt.subplots(1, len(keys) + 1, figsize=(3.2 * (len(keys) + 1), 3.4))
        axes[0].imshow(signal.values.numpy(), extent=(-1, 1, -1, 1))
        axes[0].set_title("target")
        for ax, (method, L) in zip(axes[1:], keys, strict=True):
            pred = np.clip(predictions[("2d", method, L)], 0, 1)
            mask = ~signal.train.numpy()
            err = np.mean((pred[mask] - signal.values.numpy()[mask]) ** 2)
            ax.imshow(pred, extent=(-1, 1, -1, 1))
            label = "no encoding" if method == "none" else f"{method}, L={L}"
            ax.set_title(f"{label}\n{-10 * np.log10(err):.1f} dB held out", fontsize=9)
        for ax in axes:
            ax.set_xlabel("x [dimensionless]")
            ax.set_ylabel("y [dimensionless]")
    else:
        fig, axes = plt.subplots(1, 2, figsize=(12, 3.6))
        x = signal.coords[:, 0].numpy()
        for ax, window in zip(axes, [(-1, 1), (0.0, 0.25)], strict=True):
            sel = (x >= window[0]) & (x <= window[1])
            ax.plot(x[sel], signal.values[sel, 0].numpy(), "k", lw=2, label="target")
            for method, L in keys:
                label = "no encoding" if method == "none" else f"{method}, L={L}"
                ax.plot(x[sel], predictions[("1d", method, L)][sel, 0], lw=1, label=label)
            ax.set_xlabel("x [dimensionless]")
            ax.set_ylabel("f(x) [dimensionless]")
            ax.set_title(f"1D fits on [{window[0]}, {window[1]}]")
            ax.legend(fontsize=7)
    fig.suptitle("Final fits (trained on every other grid point)")
    fig.tight_layout()
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=110)
    return fig
