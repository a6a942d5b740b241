"""``nerf-edu bench ode`` — Chapter 1's measurement: closed forms vs scipy solvers vs Monte Carlo.

Four problems (:func:`nerf_edu.physics.standard_problems`: smooth, stiff 1e4, stiff 1e6,
piecewise) × six ``solve_ivp`` methods × tolerances, plus the closed form on each problem and the
two Monte Carlo transmittance estimators on the smooth one. Every solve is capped at
``MAX_NFEV`` right-hand-side evaluations, so an explicit method on the 1e6 problem is recorded
as "gave up after N evaluations" instead of running for minutes. ``fast=True`` keeps the same
code path with one timing repeat and smaller Monte Carlo sizes.

>>> rep = run(fast=True)            # doctest: +SKIP
>>> rep.where(problem="stiff 1e6", method="RK45")[0]["status"]   # doctest: +SKIP
-2
"""

from __future__ import annotations

import numpy as np

from nerf_edu.instrument import Report, work_precision_plot
from nerf_edu.physics import (
    CLOSED_FORM,
    EXPLICIT_METHODS,
    METHODS,
    get_problem,
    monte_carlo_records,
    standard_problems,
    work_precision,
)

__all__ = ["COLUMNS", "MAX_NFEV", "MC_S", "best_nfev_at", "plot", "run", "sizes"]

COLUMNS = ["problem", "method", "rtol", "n", "error", "seconds", "nfev", "njev", "message"]

#: The work budget of one solve (right-hand-side evaluations).
MAX_NFEV = 30_000

#: Monte Carlo estimates T(MC_S) of the smooth medium: a ray short enough that T ~ 0.3 (on the
#: whole ray T ~ 5e-4 and a 0/1 estimator would need ~1e6 walks for one digit).
MC_S = 1.5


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


def plot(report: Report, path=None):
    """The work–precision diagram: error against seconds, one panel per problem."""
    records = [r for r in report.records if r.get("error") is not None]
    return work_precision_plot(
        records, path, x="seconds", y="error", group="method", facet="problem", order="rtol",
        title="Chapter 1: relative error vs wall-clock time (missing points: gave up)",
        xlabel="wall-clock time per solve [s]",
        ylabel="relative error [dimensionless]",
    )
