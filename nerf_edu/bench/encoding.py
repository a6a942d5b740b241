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

:func:`learning_times` measures spectral bias itself: the same network, without an encoding,
fits a sum of equal sinusoids (:func:`sines_signal`), and the step at which each frequency's
residual has fallen to 1/e of its start is recorded; :func:`growth_fits` fits those times with a
power law and with an exponential in the frequency.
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
    "SINE_FREQUENCIES",
    "FitResult",
    "LearningTimes",
    "Signal",
    "component_amplitudes",
    "encoding_config",
    "final",
    "fit",
    "growth_fits",
    "image_signal",
    "learning_times",
    "nyquist_level",
    "plot",
    "plot_fits",
    "plot_learning_times",
    "procedural_image",
    "psnr",
    "run",
    "signal_1d",
    "sines_signal",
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


#: Frequencies k of :func:`sines_signal`'s terms sin(πkx) (k periods on [−1, 1]); ``--fast``
#: measures those up to ``sizes(True)["sine_k_max"]``.
SINE_FREQUENCIES = (1, 2, 3, 4, 6, 8, 12, 16, 24, 32)


def sizes(fast: bool) -> dict[str, int]:
    """The only thing ``--fast`` changes: steps, image side, 1D grid points; for
    :func:`learning_times`, the highest frequency and the most steps."""
    if fast:
        return {"steps": 200, "image_size": 64, "n_1d": 512, "eval_every": 25,
                "sine_k_max": 16, "sine_steps": 3000}
    return {"steps": 2000, "image_size": 128, "n_1d": 1024, "eval_every": 100,
            "sine_k_max": 32, "sine_steps": 30000}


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


# --------------------------------------------------------------------------------------------
# Spectral bias measured: how the time to learn a frequency grows with the frequency
# --------------------------------------------------------------------------------------------


def sines_signal(n: int = 512, ks: Sequence[int] = SINE_FREQUENCIES[:8],
                 amplitude: float | None = None) -> Signal:
    r"""A sum of equal sinusoids on the grid of :func:`signal_1d`:

    .. math:: f(x) = \tfrac12 + a\sum_k \sin(\pi k x + \phi_k), \qquad a = 0.4/K

    (K terms, so that f stays in [0.1, 0.9]; fixed phases φ_k). Every k is an integer below half
    the m = n/2 training points (the training grid's Nyquist limit), so each term is one bin of
    that grid's discrete Fourier transform (:func:`component_amplitudes` reads it back
    exactly).

    >>> sig = sines_signal(256, (1, 4))
    >>> [round(float(a), 6) for a in component_amplitudes(sig.values[sig.train, 0] - 0.5,
    ...                                                    sig.coords[sig.train, 0], (1, 2, 4))]
    [0.2, 0.0, 0.2]
    """
    ks = tuple(int(k) for k in ks)
    m = n // 2
    if n < 64 or n % 2:
        raise ValueError(f"sines_signal: n must be an even int >= 64, got {n!r}")
    if not ks or len(set(ks)) != len(ks) or min(ks) < 1 or max(ks) >= m // 2:
        raise ValueError(f"sines_signal: ks must be distinct integers in 1..{m // 2 - 1} "
                         f"(below half the {m} training points), got {ks!r}")
    a = 0.4 / len(ks) if amplitude is None else float(amplitude)
    x = _grid_1d(n)
    phases = torch.rand(len(ks), generator=torch.Generator().manual_seed(1),
                        dtype=torch.float64) * 2 * math.pi
    f = 0.5 + a * sum(torch.sin(math.pi * k * x + ph) for k, ph in zip(ks, phases, strict=True))
    return Signal("sines", x[:, None], f[:, None], torch.arange(n) % 2 == 0)


def component_amplitudes(values: torch.Tensor, x: torch.Tensor, ks: Sequence[int]) -> np.ndarray:
    r"""Amplitude :math:`|\tfrac{2}{m}\sum_i v_i e^{-i\pi k x_i}|` of each frequency k in
    ``values`` (m,) sampled at equispaced ``x`` (m,) that span one period of length 2: the
    magnitude of the discrete Fourier transform's bin k, exact for integer 0 < k < m/2 (an
    amplitude-a sinusoid gives a, the other bins nothing)."""
    v = values.detach().reshape(-1).double()
    xs = x.reshape(-1).double()
    k = torch.as_tensor([float(k) for k in ks], dtype=torch.float64)
    phase = math.pi * k[:, None] * xs[None, :]
    re, im = torch.cos(phase) @ v, torch.sin(phase) @ v
    return (2.0 / v.numel() * torch.sqrt(re**2 + im**2)).numpy()


@dataclass
class LearningTimes:
    """What :func:`learning_times` measured: for each frequency of ``ks``, ``steps`` (the first
    step at which its residual amplitude is at most ``threshold`` times its amplitude at step 0;
    ``None`` if it never got there) and ``relative`` (steps + 1, K): that ratio at every step.
    ``seconds``: the training time (one torch thread)."""

    ks: tuple[int, ...]
    steps: list[int | None]
    relative: np.ndarray
    threshold: float
    seed: int
    seconds: float

    def reached(self) -> tuple[list[int], list[int]]:
        """(ks, steps) of the frequencies that reached the threshold."""
        pairs = [(k, t) for k, t in zip(self.ks, self.steps, strict=True) if t is not None]
        return [k for k, _ in pairs], [t for _, t in pairs]

    def fits(self) -> dict[str, dict[str, float]]:
        """:func:`growth_fits` of the frequencies that reached the threshold."""
        return growth_fits(*self.reached())


def learning_times(
    fast: bool = False,
    ks: Sequence[int] | None = None,
    *,
    threshold: float = 1 / math.e,
    max_steps: int | None = None,
    n: int | None = None,
    seed: int = 0,
    width: int = 128,
    depth: int = 3,
    lr: float = 2e-3,
) -> LearningTimes:
    r"""Spectral bias, measured: :func:`fit`'s network without an encoding (``MLP(x)``, same
    width, depth, sigmoid output, full-batch Adam at the same rate, on every other grid point)
    fits :func:`sines_signal`, and after every step the residual on the training points,
    :math:`r = f_\theta - f`, is split into its frequencies (:func:`component_amplitudes`).
    A frequency is *learned* at the first step where its amplitude has fallen to ``threshold``
    of its amplitude at step 0 — by default 1/e, the time constant
    :math:`\tau_k = 1/(\eta\lambda_k)` of :math:`r_k(t) = r_k(0)e^{-\eta\lambda_k t}` in the
    kernel picture. Training stops when every frequency is learned, or after ``max_steps``.

    Defaults: :func:`sizes`' ``n_1d`` points, the :data:`SINE_FREQUENCIES` up to ``sine_k_max``
    and ``sine_steps`` steps at most.
    """
    cfg = sizes(fast)
    n = n or cfg["n_1d"]
    ks = tuple(ks or [k for k in SINE_FREQUENCIES if k <= cfg["sine_k_max"]])
    max_steps = max_steps or cfg["sine_steps"]
    if not 0 < threshold < 1:
        raise ValueError(f"learning_times: threshold must be in (0, 1), got {threshold!r}")
    signal = sines_signal(n, ks)
    mask = signal.train
    x_train = signal.coords[mask].float()
    y_train = signal.values[mask].float()
    with torch_threads(1):
        torch.manual_seed(seed)
        model = MLP(1, 1, width=width, depth=depth, out_activation="sigmoid")
        opt = torch.optim.Adam(model.parameters(), lr=lr)
        amplitudes: list[np.ndarray] = []
        learned = np.zeros(len(ks), dtype=bool)
        seconds = 0.0
        for step in range(max_steps + 1):
            with Stopwatch() as sw:
                opt.zero_grad(set_to_none=True)
                pred = model(x_train)  # the residual before this step's update
            seconds += sw.seconds
            amplitudes.append(component_amplitudes(pred - y_train, x_train, ks))
            if step:
                learned |= amplitudes[-1] <= threshold * amplitudes[0]
            if learned.all() or step == max_steps:
                break
            with Stopwatch() as sw:
                loss = torch.mean((pred - y_train) ** 2)
                loss.backward()
                opt.step()
            seconds += sw.seconds
    relative = np.asarray(amplitudes) / amplitudes[0]
    steps: list[int | None] = []
    for j in range(len(ks)):
        below = np.flatnonzero(relative[:, j] <= threshold)
        steps.append(int(below[0]) if below.size else None)
    return LearningTimes(ks, steps, relative, threshold, seed, seconds)


def growth_fits(ks: Sequence[float], steps: Sequence[float]) -> dict[str, dict[str, float]]:
    r"""Two least-squares lines through :math:`\ln t_k` (t: the steps to learn frequency k):

    - ``power``: :math:`\ln t = \ln C + p \ln k`, i.e. :math:`t = C k^p` (``exponent`` p);
    - ``exponential``: :math:`\ln t = \ln C + b k`, i.e. :math:`t = C e^{bk}` (``rate`` b);

    each with ``rms``, the root-mean-square residual of :math:`\ln t` (the same number of
    parameters in both, so the smaller rms is the better description).

    >>> fits = growth_fits([1, 2, 4, 8], [3, 12, 48, 192])  # t = 3 k^2
    >>> round(fits["power"]["exponent"], 6), round(fits["power"]["rms"], 6)
    (2.0, 0.0)
    >>> fits["exponential"]["rms"] > 0.1
    True
    """
    k = np.asarray(ks, dtype=float)
    t = np.asarray(steps, dtype=float)
    if k.shape != t.shape or k.size < 3:
        raise ValueError(f"growth_fits: need at least 3 (k, steps) pairs, got {k.size} and "
                         f"{t.size}")
    if (k <= 0).any() or (t <= 0).any():
        raise ValueError("growth_fits: frequencies and steps must be > 0")
    log_t = np.log(t)
    out = {}
    for name, xs, key in (("power", np.log(k), "exponent"), ("exponential", k, "rate")):
        slope, intercept = np.polyfit(xs, log_t, 1)
        resid = log_t - (intercept + slope * xs)
        out[name] = {key: float(slope), "log_prefactor": float(intercept),
                     "rms": float(np.sqrt(np.mean(resid**2)))}
    return out


def plot_learning_times(results: Sequence[LearningTimes], path: str | Path | None = None):
    """Left: the relative residual amplitude of each frequency against steps (the first
    result), with the threshold. Right: the steps to learn each frequency against k, log–log,
    for every result (seed), with its power-law fit (solid) and exponential fit (dashed)."""
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(12, 4.2))
    first = results[0]
    cmap = plt.get_cmap("viridis")
    steps = np.arange(first.relative.shape[0])
    for j, k in enumerate(first.ks):
        left.plot(steps[1:], first.relative[1:, j], color=cmap(j / max(1, len(first.ks) - 1)),
                  lw=1.2, label=f"k = {k}")
    level = "1/e" if math.isclose(first.threshold, 1 / math.e) else f"{first.threshold:.3g}"
    left.axhline(first.threshold, color="k", ls=":", lw=1, label=f"threshold {level}")
    left.set_xscale("log")
    left.set_yscale("log")
    left.set_xlabel("training steps [count]")
    left.set_ylabel("residual amplitude / initial [dimensionless]")
    left.set_title(f"each frequency's residual (no encoding, seed {first.seed})", fontsize=10)
    left.grid(True, which="both", alpha=0.3)
    left.legend(fontsize=7, ncol=2)
    for i, res in enumerate(results):
        ks, ts = res.reached()
        color = f"C{i}"
        right.plot(ks, ts, "o", color=color, label=f"seed {res.seed}")
        if len(ks) >= 3:
            fits = res.fits()
            kk = np.geomspace(min(ks), max(ks), 100)
            power, expo = fits["power"], fits["exponential"]
            right.plot(kk, np.exp(power["log_prefactor"]) * kk ** power["exponent"], "-",
                       color=color, lw=1,
                       label=f"$C k^p$, p = {power['exponent']:.2f} (rms {power['rms']:.2f})")
            right.plot(kk, np.exp(expo["log_prefactor"] + expo["rate"] * kk), "--", color=color,
                       lw=1, label=f"$C e^{{bk}}$ (rms {expo['rms']:.2f})")
    right.set_xscale("log")
    right.set_yscale("log")
    right.set_xticks(list(first.ks), [str(k) for k in first.ks])
    right.xaxis.set_minor_locator(plt.NullLocator())
    right.set_xlabel("frequency k of sin(πkx) [periods on the interval]")
    right.set_ylabel("steps to learn it [count]")
    right.set_title("time to learn a frequency", fontsize=10)
    right.grid(True, which="both", alpha=0.3)
    right.legend(fontsize=7)
    fig.suptitle("Spectral bias measured: an MLP without encoding fitting a sum of sinusoids")
    fig.tight_layout()
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=110)
    return fig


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
