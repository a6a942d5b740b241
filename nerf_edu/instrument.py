"""The one measurement path: timers, records, sweeps, tables, work–precision plots, JSON.

Every benchmark (``nerf-edu bench …``), every test figure and every notebook plot in the book goes
through this module, so that "how far from the reference" and "how many seconds it took" are always
measured the same way.

A *record* is a flat ``dict`` describing one measured point. It has at least ``method`` and
``seconds``, an accuracy field (``error`` or ``psnr``) where one applies, the parameters that were
varied (``problem``, ``rtol``, ``n``, …) and the work counters that apply (``nfev``, ``samples``,
``params``, ``steps``). A :class:`Report` is a topic plus a list of records plus a description of
the machine they were measured on.

>>> t = measure(sum, range(1000), repeats=3)
>>> t.repeats, t.min <= t.median
(3, True)
"""

from __future__ import annotations

import itertools
import json
import math
import os
import platform
import statistics
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "FAST_ENV",
    "Report",
    "Stopwatch",
    "Timing",
    "fast_mode",
    "fit_order",
    "format_table",
    "machine_info",
    "measure",
    "progress",
    "paired_difference",
    "record",
    "seed_spread",
    "source",
    "sweep",
    "work_precision_plot",
]

#: Environment variable that switches notebooks and benchmarks to their quick mode (CI sets it).
FAST_ENV = "NERF_EDU_FAST"


def fast_mode(default: bool = False) -> bool:
    """True when ``NERF_EDU_FAST`` is set to a true value (``1``, ``true``, ``yes``).

    Notebooks read this once at the top: the fast mode changes one size parameter, never the
    code path, so CI executes exactly what the full-size run executes.
    """
    value = os.environ.get(FAST_ENV)
    if value is None:
        return default
    return value.strip().lower() in {"1", "true", "yes", "on"}


def source(obj: Any, start: str | None = None, stop: str | None = None) -> str:
    """The library's own code of ``obj`` (a function, method or class) as it is on disk, for a
    chapter to print under the derivation it implements — read, never copied, so the text
    cannot drift from the code. ``start``: begin at the first line containing this text (e.g.
    skip the argument checks); ``stop``: end before the first later line containing it. The
    lines are dedented.

    >>> print(source(fast_mode, start="value =", stop="return value"))
    value = os.environ.get(FAST_ENV)
    if value is None:
        return default
    """
    import inspect
    import textwrap

    lines = inspect.getsource(obj).splitlines()
    first = 0
    if start is not None:
        hits = [i for i, line in enumerate(lines) if start in line]
        if not hits:
            raise ValueError(f"source: {start!r} is not in the code of {obj.__qualname__}")
        first = hits[0]
    last = len(lines)
    if stop is not None:
        hits = [i for i, line in enumerate(lines) if stop in line and i > first]
        if not hits:
            raise ValueError(f"source: {stop!r} is not in the code of {obj.__qualname__} "
                             f"after {start!r}")
        last = hits[0]
    return textwrap.dedent("\n".join(lines[first:last])).rstrip()


def progress(iterable: Iterable | None = None, **kwargs: Any):
    """A tqdm progress bar (the project's one progress display), shown only on a terminal
    (``disable=False`` means "where it can be seen": tqdm's ``disable=None``), so that notebook
    outputs, CI logs and captured error output stay readable; ``disable=True`` hides it."""
    from tqdm.auto import tqdm

    if kwargs.get("disable") is False:
        kwargs["disable"] = None
    kwargs.setdefault("leave", False)
    kwargs.setdefault("mininterval", 1.0)
    return tqdm(iterable, **kwargs)


# --------------------------------------------------------------------------------------------
# Timers
# --------------------------------------------------------------------------------------------


class Stopwatch:
    """Context manager measuring wall-clock seconds with :func:`time.perf_counter`, and the CPU
    seconds the process used meanwhile (all its threads, :func:`time.process_time`) in
    ``cpu_seconds``: the measure that another program on the same cores does not inflate.

    >>> with Stopwatch() as sw:
    ...     _ = sum(range(100))
    >>> sw.seconds >= 0 and sw.cpu_seconds >= 0
    True
    """

    def __init__(self, sync: Callable[[], None] | None = None) -> None:
        self.sync = sync
        self.seconds = self.cpu_seconds = math.nan

    def __enter__(self) -> Stopwatch:
        if self.sync is not None:
            self.sync()
        self._cpu = time.process_time()
        self._start = time.perf_counter()
        return self

    def __exit__(self, *exc: object) -> None:
        if self.sync is not None:
            self.sync()
        self.seconds = time.perf_counter() - self._start
        self.cpu_seconds = time.process_time() - self._cpu


@dataclass(frozen=True)
class Timing:
    """Result of :func:`measure`: the fastest and median of ``repeats`` timed calls (seconds),
    every individual time, and the value returned by the last call."""

    min: float
    median: float
    repeats: int
    times: tuple[float, ...]
    value: Any = field(default=None, repr=False, compare=False)


def measure(
    fn: Callable[..., Any],
    *args: Any,
    repeats: int = 5,
    warmup: int = 1,
    min_seconds: float = 0.0,
    max_repeats: int = 1000,
    sync: Callable[[], None] | None = None,
    **kwargs: Any,
) -> Timing:
    """Time ``fn(*args, **kwargs)``: ``warmup`` untimed calls, then at least ``repeats`` timed
    calls, and more (up to ``max_repeats``) until their total reaches ``min_seconds``.

    Report the *minimum* as the cost of the code (noise on a shared machine only ever adds
    time) and the *median* as what a user typically sees. ``sync`` is called before and after
    each timed call (e.g. ``torch.cuda.synchronize``) so asynchronous devices are timed honestly.
    """
    if repeats < 1:
        raise ValueError(f"measure: repeats must be >= 1, got {repeats}")
    for _ in range(max(0, warmup)):
        fn(*args, **kwargs)
    times: list[float] = []
    value = None
    while len(times) < repeats or (sum(times) < min_seconds and len(times) < max_repeats):
        with Stopwatch(sync) as sw:
            value = fn(*args, **kwargs)
        times.append(sw.seconds)
    return Timing(min(times), statistics.median(times), len(times), tuple(times), value)


# --------------------------------------------------------------------------------------------
# Records, sweeps, reports
# --------------------------------------------------------------------------------------------


def _plain(value: Any) -> Any:
    """Convert numpy/torch scalars and arrays to JSON-friendly Python values."""
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if hasattr(value, "item") and hasattr(value, "numel") and value.numel() == 1:  # torch
        return value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None if math.isnan(value) else ("inf" if value > 0 else "-inf")
    return value


def record(method: str, *, seconds: float, error: float | None = None, **fields: Any) -> dict:
    """One measured point: ``method``, ``seconds``, ``error`` (or e.g. ``psnr`` in ``fields``),
    plus the parameters and work counters of the measurement.

    >>> record("RK45", seconds=0.01, error=1e-9, problem="stiff", rtol=1e-6, nfev=120)["nfev"]
    120
    """
    if not isinstance(method, str) or not method:
        raise ValueError("record: 'method' must be a non-empty string")
    if not (isinstance(seconds, (int, float)) and seconds >= 0) and not math.isnan(seconds):
        raise ValueError(f"record: 'seconds' must be a non-negative number, got {seconds!r}")
    out: dict[str, Any] = {"method": method, "seconds": float(seconds)}
    if error is not None:
        out["error"] = float(error)
    out.update(fields)
    return out


def sweep(
    fn: Callable[..., dict | Sequence[dict]],
    grid: Mapping[str, Sequence[Any]],
    *,
    desc: str = "sweep",
    show_progress: bool = True,
) -> list[dict]:
    """Call ``fn(**point)`` for every point of the Cartesian product of ``grid`` and collect the
    records it returns (a dict or a list of dicts), each updated with the point's parameters
    (the record's own values win when both name a key).

    >>> recs = sweep(lambda n: record("x", seconds=0.0, error=1 / n), {"n": [1, 2]},
    ...              show_progress=False)
    >>> [(r["n"], r["error"]) for r in recs]
    [(1, 1.0), (2, 0.5)]
    """
    keys = list(grid)
    combos = itertools.product(*(grid[k] for k in keys))
    points = [dict(zip(keys, values, strict=True)) for values in combos]
    iterator = progress(points, desc=desc) if show_progress else points
    records: list[dict] = []
    for point in iterator:
        result = fn(**point)
        for rec in [result] if isinstance(result, Mapping) else result:
            records.append({**point, **rec})
    return records


def machine_info() -> dict:
    """What the numbers were measured on: platform, processor, cores and library versions."""
    info: dict[str, Any] = {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "python": platform.python_version(),
        "cpu_count": os.cpu_count(),
        "numpy": np.__version__,
    }
    try:
        import scipy

        info["scipy"] = scipy.__version__
    except ImportError:  # pragma: no cover
        pass
    try:
        import torch

        info["torch"] = torch.__version__
        info["torch_threads"] = torch.get_num_threads()
        if torch.cuda.is_available():
            info["cuda_device"] = torch.cuda.get_device_name(0)
    except ImportError:  # pragma: no cover
        pass
    return info


def _fmt(value: Any) -> str:
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if value == 0:
            return "0"
        if abs(value) >= 1e5 or abs(value) < 1e-3:
            return f"{value:.3e}"
        return f"{value:.4g}"
    if value is None:
        return "-"
    return str(value)


def format_table(
    records: Sequence[Mapping[str, Any]], columns: Sequence[str] | None = None
) -> str:
    """A fixed-width text table of ``records`` (one row each) over ``columns`` (default: every
    key, in first-seen order). Missing values print as ``-``."""
    if columns is None:
        columns = list(dict.fromkeys(k for rec in records for k in rec))
    rows = [[_fmt(rec.get(c)) for c in columns] for rec in records]
    widths = [max([len(c)] + [len(r[i]) for r in rows]) for i, c in enumerate(columns)]
    line = "  ".join(c.ljust(w) for c, w in zip(columns, widths, strict=True))
    rule = "  ".join("-" * w for w in widths)
    body = ["  ".join(v.rjust(w) for v, w in zip(r, widths, strict=True)) for r in rows]
    return "\n".join([line, rule, *body])


@dataclass
class Report:
    """A topic, its records and the machine they were measured on.

    ``to_json`` writes ``{"topic", "machine", "records"}``, the format every ``nerf-edu bench``
    shares; ``Report.from_json`` reads it back.
    """

    topic: str
    records: list[dict] = field(default_factory=list)
    machine: dict = field(default_factory=machine_info)
    notes: list[str] = field(default_factory=list)

    def add(self, rec: Mapping[str, Any]) -> None:
        self.records.append(dict(rec))

    def extend(self, recs: Iterable[Mapping[str, Any]]) -> None:
        self.records.extend(dict(r) for r in recs)

    def where(self, **conditions: Any) -> list[dict]:
        """The records whose fields equal every given value."""
        return [r for r in self.records if all(r.get(k) == v for k, v in conditions.items())]

    def table(self, columns: Sequence[str] | None = None, **conditions: Any) -> str:
        return format_table(self.where(**conditions) if conditions else self.records, columns)

    def to_dict(self) -> dict:
        out = {"topic": self.topic, "machine": self.machine, "records": self.records}
        if self.notes:
            out["notes"] = self.notes
        return _plain(out)

    def to_json(self, path: str | os.PathLike) -> Path:
        """Write the report atomically (temporary file, then rename)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(self.to_dict(), indent=2, allow_nan=False) + "\n")
        os.replace(tmp, path)
        return path

    @classmethod
    def from_json(cls, path: str | os.PathLike) -> Report:
        data = json.loads(Path(path).read_text())
        for key in ("topic", "records"):
            if key not in data:
                raise ValueError(f"{path}: missing field '{key}'; not a nerf-edu bench report")
        return cls(data["topic"], data["records"], data.get("machine", {}), data.get("notes", []))


# --------------------------------------------------------------------------------------------
# Analysis and plots
# --------------------------------------------------------------------------------------------


def seed_spread(records: Iterable[Mapping[str, Any]], value: str = "psnr",
                by: str = "method") -> list[dict]:
    """Mean and spread of ``value`` over repeated runs (seeds), per ``by``: one dict per group,
    in first-seen order, with ``n``, ``mean``, ``std`` (sample standard deviation, ``ddof=1``;
    0 for one run), ``se`` (standard error ``std / sqrt(n)``), ``min``, ``max`` and the
    ``values``.

    >>> rows = seed_spread([{"method": "a", "psnr": 20.0}, {"method": "a", "psnr": 22.0}])
    >>> rows[0]["mean"], rows[0]["std"], rows[0]["min"], rows[0]["max"]
    (21.0, 1.4142135623730951, 20.0, 22.0)
    """
    groups: dict[Any, list[float]] = {}
    for rec in records:
        groups.setdefault(rec[by], []).append(float(rec[value]))
    out = []
    for name, values in groups.items():
        n = len(values)
        mean = sum(values) / n
        std = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1)) if n > 1 else 0.0
        out.append({by: name, "n": n, "mean": mean, "std": std, "se": std / math.sqrt(n),
                    "min": min(values), "max": max(values), "values": values})
    return out


def paired_difference(records: Iterable[Mapping[str, Any]], a: Any, b: Any,
                      value: str = "psnr", by: str = "method", pair: str = "seed") -> dict:
    """``value`` of ``a`` minus that of ``b``, paired by ``pair`` (the same seed: same data,
    initial draws and batches where the two runs share them): ``n``, ``mean``, ``std``,
    ``se``, ``min``, ``max``, ``values`` and ``resolved`` — True when the margin exceeds the
    spread: every pair differs with the same sign and ``|mean| > 2 se`` (with 3 seeds that is
    the least a claim "a beats b" needs). A claim is asserted only when it is resolved.

    >>> recs = [{"method": m, "seed": s, "psnr": p} for m, s, p in
    ...         [("a", 0, 21.0), ("b", 0, 20.0), ("a", 1, 22.0), ("b", 1, 20.5),
    ...          ("a", 2, 21.5), ("b", 2, 20.4)]]
    >>> d = paired_difference(recs, "a", "b")
    >>> round(d["mean"], 3), d["resolved"]
    (1.2, True)
    """
    values: dict[Any, dict[Any, float]] = {}
    for rec in records:
        if rec[by] in (a, b):
            values.setdefault(rec[pair], {})[rec[by]] = float(rec[value])
    diffs = [v[a] - v[b] for v in values.values() if a in v and b in v]
    if not diffs:
        raise ValueError(f"paired_difference: no {pair} has both {a!r} and {b!r}")
    row = seed_spread([{"d": 0, "v": d} for d in diffs], value="v", by="d")[0]
    same_sign = all(d > 0 for d in diffs) or all(d < 0 for d in diffs)
    row["resolved"] = bool(len(diffs) > 1 and same_sign and abs(row["mean"]) > 2 * row["se"])
    del row["d"]
    return row


def fit_order(sizes: Sequence[float], errors: Sequence[float]) -> float:
    """Observed convergence order p of ``error ≈ C·size^(−p)``: minus the least-squares slope of
    log(error) against log(size). Points with zero or non-finite error are ignored.

    >>> round(fit_order([10, 20, 40, 80], [1e-2, 2.5e-3, 6.25e-4, 1.5625e-4]), 6)
    2.0
    """
    n = np.asarray(sizes, dtype=float)
    e = np.asarray(errors, dtype=float)
    keep = np.isfinite(e) & (e > 0) & np.isfinite(n) & (n > 0)
    if keep.sum() < 2:
        raise ValueError("fit_order: need at least two points with finite, positive error")
    slope = np.polyfit(np.log(n[keep]), np.log(e[keep]), 1)[0]
    return float(-slope)


def work_precision_plot(
    records: Sequence[Mapping[str, Any]],
    path: str | os.PathLike | None = None,
    *,
    x: str = "seconds",
    y: str = "error",
    group: str = "method",
    facet: str | None = "problem",
    logx: bool = True,
    logy: bool = True,
    title: str | None = None,
    xlabel: str | None = None,
    ylabel: str | None = None,
    floor: float = 1e-17,
    order: str | None = None,
):
    """Work–precision diagram: ``y`` against ``x`` (log–log by default), one line per ``group``
    value, one panel per ``facet`` value. Zero errors are drawn at ``floor`` (they are below
    float64's resolution, not "infinitely good"). Points of a line are joined in the order of the
    field ``order`` (e.g. ``"rtol"``, so noisy timings do not zigzag), by default in ``x`` order.
    Returns the matplotlib figure and writes a PNG
    when ``path`` is given.
    """
    import matplotlib.pyplot as plt

    facets = list(dict.fromkeys(r.get(facet) for r in records)) if facet else [None]
    ncols = min(3, len(facets))
    nrows = math.ceil(len(facets) / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(5.2 * ncols, 4.0 * nrows), squeeze=False)
    labels = {"seconds": "wall-clock time [s]", "error": "error vs reference [dimensionless]"}
    for ax, facet_value in zip(axes.flat, facets, strict=False):
        subset = [r for r in records if facet is None or r.get(facet) == facet_value]
        for name in dict.fromkeys(r.get(group) for r in subset):
            line = [
                r
                for r in subset
                if r.get(group) == name and r.get(x) is not None and r.get(y) is not None
                and isinstance(r[y], (int, float)) and math.isfinite(r[y])
            ]
            if not line:
                continue
            line.sort(key=lambda r: (r.get(order) is None, r.get(order)) if order else r[x])
            xs = np.array([r[x] for r in line], dtype=float)
            ys = np.array([r[y] for r in line], dtype=float)
            if logy:
                ys = np.maximum(ys, floor)
            ax.plot(xs, ys, marker="o", ms=3.5, lw=1.2, label=str(name))
        if logx:
            ax.set_xscale("log")
        if logy:
            ax.set_yscale("log")
        ax.set_xlabel(xlabel or labels.get(x, x))
        ax.set_ylabel(ylabel or labels.get(y, y))
        if facet is not None:
            ax.set_title(f"{facet} = {facet_value}")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    for ax in list(axes.flat)[len(facets):]:
        ax.set_visible(False)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=110)
    return fig
