"""``nerf-edu bench ode`` — Chapter 1's measurement: closed forms vs scipy solvers vs Monte Carlo.

Four problems (:func:`nerf_edu.physics.standard_problems`: smooth, stiff 1e4, stiff 1e6,
piecewise) × six ``solve_ivp`` methods × tolerances, plus the closed form on each problem and the
two Monte Carlo transmittance estimators on the smooth one. Every solve is capped at
``MAX_NFEV`` right-hand-side evaluations, so an explicit method on the 1e6 problem is recorded
as "gave up after N evaluations" instead of running for minutes. ``fast=True`` keeps the same
code path with one timing repeat and smaller Monte Carlo sizes.

The closed form is timed per call (batches of back-to-back calls, see
:func:`~nerf_edu.physics.workprecision.closed_form_timing`); :func:`speedups` compares it, on
each problem with constant coefficients, with the fastest solver that is as accurate
(error <= ``MATCHED_ERROR``), and the report's notes say by how much.

>>> rep = run(fast=True)            # doctest: +SKIP
>>> rep.where(problem="stiff 1e6", method="RK45")[0]["status"]   # doctest: +SKIP
-2
"""

from __future__ import annotations

import numpy as np

from nerf_edu.instrument import Report, work_precision_plot
from nerf_edu.physics import (
    CLOSED_FORM,
    COEFFICIENTS,
    EXPLICIT_METHODS,
    METHODS,
    get_problem,
    monte_carlo_records,
    standard_problems,
    work_precision,
)

__all__ = [
    "COLUMNS",
    "MATCHED_ERROR",
    "MAX_NFEV",
    "MC_S",
    "SPEEDUP_COLUMNS",
    "best_nfev_at",
    "constant_problems",
    "plot",
    "run",
    "sizes",
    "speedups",
]

COLUMNS = ["problem", "method", "rtol", "n", "error", "seconds", "nfev", "njev", "message"]

#: The work budget of one solve (right-hand-side evaluations).
MAX_NFEV = 30_000

#: Monte Carlo estimates T(MC_S) of the smooth medium: a ray short enough that T ~ 0.3 (on the
#: whole ray T ~ 5e-4 and a 0/1 estimator would need ~1e6 walks for one digit).
MC_S = 1.5

#: The error at which the closed form and the solvers are compared by time.
MATCHED_ERROR = 1e-12

#: The columns of :func:`speedups` (times in microseconds).
SPEEDUP_COLUMNS = ["problem", "closed_form_us", "closed_form_error", "solver", "solver_rtol",
                   "solver_us", "solver_error", "speedup"]


def sizes(fast: bool) -> dict:
    """The sizes of a run — the only thing ``fast`` changes."""
    return {
        "tolerances": np.logspace(-3, -10, 4 if fast else 8).tolist(),
        "repeats": 1 if fast else 3,
        "mc_ns": [100, 300, 1000, 3000, 10_000] if fast else [
            100, 300, 1000, 3000, 10_000, 30_000, 100_000],
        "mc_repeats": 16,
    }


def run(fast: bool = False) -> Report:
    """Measure every (problem, method, rtol), the closed forms and the Monte Carlo estimators."""
    size = sizes(fast)
    report = Report("ode")
    report.extend(
        work_precision(
            standard_problems(), [CLOSED_FORM, *METHODS], size["tolerances"],
            repeats=size["repeats"], max_nfev=MAX_NFEV,
        )
    )
    report.extend(monte_carlo_records(get_problem("smooth"), size["mc_ns"], s=MC_S,
                                      repeats=size["mc_repeats"]))
    gave_up = sorted({r["method"] for r in report.records if r.get("status", 0) != 0
                      and r["problem"] == "stiff 1e6"})
    report.notes.append(
        f"stiff 1e6: {', '.join(gave_up) or 'no method'} gave up after {MAX_NFEV} RHS evaluations "
        f"at every tolerance (explicit methods: {', '.join(EXPLICIT_METHODS)})"
    )
    for row in speedups(report.records):
        report.notes.append(
            f"{row['problem']}: closed form {row['closed_form_us']:.3g} µs a call (error "
            f"{row['closed_form_error']:.1e}); fastest solver at error <= {MATCHED_ERROR:g}: "
            + (f"{row['solver']} rtol={row['solver_rtol']:g}, {row['solver_us']:.4g} µs: "
               f"the closed form is {row['speedup']:.0f}x faster"
               if row["solver"] else "none reached it")
        )
    for problem in ("stiff 1e4", "stiff 1e6"):
        rk45 = best_nfev_at(report.records, problem, "RK45", 1e-6)
        radau = best_nfev_at(report.records, problem, "Radau", 1e-6)
        report.notes.append(
            f"{problem}: fewest RHS evaluations for error <= 1e-6: RK45 {rk45 or 'never reached'}, "
            f"Radau {radau}"
        )
    return report


def best_nfev_at(records, problem: str, method: str, error: float) -> int | None:
    """The fewest ``nfev`` with which ``method`` reached relative ``error`` (or better) on
    ``problem`` in ``records``; None if it never did."""
    hits = [
        r["nfev"] for r in records
        if r["problem"] == problem and r["method"] == method and r.get("error") is not None
        and r["error"] <= error
    ]
    return min(hits) if hits else None


def constant_problems() -> list[str]:
    """The standard problems whose four coefficients are numbers (a homogeneous medium)."""
    return [p.name for p in standard_problems()
            if all(isinstance(p.medium.coefficient(k), float) for k in COEFFICIENTS)]


def speedups(records, problems=None, error: float = MATCHED_ERROR) -> list[dict]:
    """Closed form against the fastest ``solve_ivp`` method at matched error, per problem
    (default: :func:`constant_problems`) that has a closed-form record in ``records``.

    Each row (:data:`SPEEDUP_COLUMNS`) holds the closed form's microseconds per call and error,
    the method, rtol, microseconds and error of the fastest successful solve with error <=
    ``error``, and ``speedup`` = solver time / closed-form time; the solver fields are None when
    no method reached ``error``.
    """
    rows = []
    for name in constant_problems() if problems is None else problems:
        closed = [r for r in records if r["problem"] == name and r["method"] == CLOSED_FORM]
        if not closed:
            continue
        c = closed[0]
        hits = [r for r in records if r["problem"] == name and r["method"] in METHODS
                and r.get("error") is not None and r["error"] <= error]
        best = min(hits, key=lambda r: r["seconds"], default=None)
        rows.append({
            "problem": name,
            "closed_form_us": c["seconds"] * 1e6,
            "closed_form_error": c["error"],
            "solver": best["method"] if best else None,
            "solver_rtol": best["rtol"] if best else None,
            "solver_us": best["seconds"] * 1e6 if best else None,
            "solver_error": best["error"] if best else None,
            "speedup": best["seconds"] / c["seconds"] if best and c["seconds"] > 0 else None,
        })
    return rows


def plot(report: Report, path=None):
    """The work–precision diagram: error against seconds, one panel per problem."""
    records = [r for r in report.records if r.get("error") is not None]
    return work_precision_plot(
        records, path, x="seconds", y="error", group="method", facet="problem", order="rtol",
        title="Chapter 1: relative error vs wall-clock time (missing points: gave up)",
        xlabel="wall-clock time per solve [s]",
        ylabel="relative error [dimensionless]",
    )
