r"""Work–precision measurements: problems × methods × tolerances → records.

Each record (made by :func:`nerf_edu.instrument.record`) holds ``problem``, ``method``, ``rtol``,
``error`` (relative, against the mpmath reference), ``seconds`` (fastest of ``repeats``), ``nfev``,
``njev``, ``status`` and ``message``. A solve that gives up or fails keeps its record with
``error = None`` and its status/message — the table shows the failure instead of hiding it.

A closed form on a homogeneous medium takes about a microsecond, and a stopwatch around one call
would add about half as much again, so its ``seconds`` are per call: the fastest of several
batches of ``calls`` back-to-back calls, divided by ``calls`` (:func:`closed_form_timing`).

>>> from nerf_edu.physics.problems import get_problem
>>> recs = work_precision([get_problem("I0 = 0")], ["closed form", "RK45"], [1e-6],
...                       show_progress=False)
>>> [(r["method"], r["error"] < 1e-5) for r in recs]
[('closed form', True), ('RK45', True)]
"""

from __future__ import annotations

from collections.abc import Sequence

from ..instrument import Timing, measure, progress, record
from .exact import solve_exact
from .montecarlo import monte_carlo_convergence
from .numeric import METHODS, solve_numeric
from .problems import Problem

__all__ = [
    "CLOSED_FORM",
    "CLOSED_FORM_BATCH_S",
    "closed_form_timing",
    "monte_carlo_records",
    "relative_error",
    "work_precision",
]

#: The method name under which :func:`~nerf_edu.physics.solve_exact` appears in the records.
CLOSED_FORM = "closed form"

#: Seconds one timed batch of closed-form calls lasts (at least); long enough that the clock's
#: resolution and overhead vanish, short enough for the fast mode.
CLOSED_FORM_BATCH_S = 0.02


def relative_error(value: float, reference) -> float:
    r""":math:`|I - I_\mathrm{ref}| / |I_\mathrm{ref}|`, computed in mpmath so the reference's
    digits beyond float64 count; when the reference is 0 the absolute error is returned.

    >>> relative_error(1.0, 1.0), relative_error(0.5, 0)
    (0.0, 0.5)
    """
    import mpmath

    with mpmath.workdps(40):
        ref = mpmath.mpf(reference)
        diff = abs(mpmath.mpf(value) - ref)
        return float(diff / abs(ref)) if ref != 0 else float(diff)


def work_precision(
    problems: Sequence[Problem],
    methods: Sequence[str],
    tolerances: Sequence[float],
    *,
    repeats: int = 1,
    max_nfev: int | None = 50_000,
    max_seconds: float | None = None,
    atol_factor: float = 1e-3,
    show_progress: bool = True,
) -> list[dict]:
    """Solve every problem with every method at every ``rtol`` (``atol = atol_factor * rtol``)
    and measure error, seconds and work. ``"closed form"`` in ``methods`` adds one record per
    problem (``rtol = None``, ``nfev = 0``). ``max_nfev``/``max_seconds`` cap each solve so that
    explicit methods on a very stiff problem give up (recorded) instead of running for minutes.
    """
    unknown = [m for m in methods if m != CLOSED_FORM and m not in METHODS]
    if unknown:
        raise ValueError(
            f"work_precision: unknown methods {unknown}; use {METHODS} or '{CLOSED_FORM}'"
        )
    refs = {p.name: p.reference() for p in problems}
    points = [(p, m, None) for p in problems for m in methods if m == CLOSED_FORM]
    points += [(p, m, r) for p in problems for m in methods if m != CLOSED_FORM for r in tolerances]
    records = []
    for problem, method, rtol in progress(points, desc="work-precision", disable=not show_progress):
        common = {"problem": problem.name, "rtol": rtol}
        if method == CLOSED_FORM:
            t, calls = closed_form_timing(problem, repeats=max(5, repeats))
            err = relative_error(t.value, refs[problem.name])
            records.append(record(method, seconds=t.min, error=err, nfev=0, njev=0, status=0,
                                  message="", calls=calls, **common))
            continue

        def solve(problem=problem, method=method, rtol=rtol):
            return solve_numeric(
                problem.medium, problem.s, problem.I0, terms=problem.terms, method=method,
                rtol=rtol, atol=atol_factor * rtol, max_nfev=max_nfev, max_seconds=max_seconds,
                on_failure="flag",
            )

        first = solve()
        seconds = first.seconds
        if first.success and repeats > 1:
            seconds = min(seconds, measure(solve, repeats=repeats - 1, warmup=0).min)
        err = relative_error(first.value, refs[problem.name]) if first.success else None
        rec = record(method, seconds=seconds, error=err, nfev=first.nfev, njev=first.njev,
                     status=first.status, message="" if first.success else first.message,
                     **common)
        rec.setdefault("error", None)  # a failed solve has no error: null in JSON, "-" in tables
        records.append(rec)
    return records


def _closed_form_batch(problem: Problem, calls: int) -> float:
    """``calls`` calls of solve_exact on ``problem`` — the call :meth:`Problem.exact` makes,
    written out so that no wrapper's cost is timed with it; returns the last value."""
    medium, s, I0, terms = problem.medium, problem.s, problem.I0, problem.terms
    value = None
    for _ in range(calls):
        value = solve_exact(medium, s, I0, terms=terms)
    return value


def closed_form_timing(problem: Problem, *, repeats: int = 5,
                       batch_seconds: float = CLOSED_FORM_BATCH_S) -> tuple[Timing, int]:
    """Seconds per call of :func:`~nerf_edu.physics.solve_exact` on ``problem``, timeit-style:
    ``calls`` grows (1, 2, 5, 10, 20, ...) until a batch of ``calls`` back-to-back calls takes
    ``batch_seconds``; then ``repeats`` batches are timed with :func:`~nerf_edu.instrument.measure`.
    Returns the Timing divided by ``calls`` (``min`` is the cost, ``value`` the result) and
    ``calls``. The loop's own cost (~20 ns a call) is included.
    """
    calls, steps = 1, (2, 2.5, 2)
    for k in range(60):
        if measure(_closed_form_batch, problem, calls, repeats=1, warmup=0).min >= batch_seconds:
            break
        calls = int(calls * steps[k % 3])
    t = measure(_closed_form_batch, problem, calls, repeats=repeats, warmup=1)
    per_call = Timing(t.min / calls, t.median / calls, t.repeats,
                      tuple(x / calls for x in t.times), t.value)
    return per_call, calls


def monte_carlo_records(problem: Problem, ns: Sequence[int], *, repeats: int = 16,
                        estimators: Sequence[str] = ("delta tracking", "ratio tracking"),
                        s: float | None = None, seed: int = 0) -> list[dict]:
    """Monte Carlo transmittance records for ``problem``'s medium on ``[0, s]`` (default: the
    problem's ray; see :func:`~nerf_edu.physics.monte_carlo_convergence`), against the mpmath
    transmittance. ``problem`` in the records reads ``"<name>: T(s)"``."""
    from .reference import reference_transmittance

    if problem.majorant is None:
        raise ValueError(f"problem {problem.name!r} has no majorant; Monte Carlo needs one")
    s = problem.s if s is None else s
    exact = float(reference_transmittance(problem.medium, s,
                                          mp_coefficients=problem.mp_coefficients))
    out = []
    for k, name in enumerate(estimators):
        for rec in monte_carlo_convergence(
            problem.medium, s, majorant=problem.majorant, exact=exact, ns=ns,
            repeats=repeats, estimator=name, seed=seed + k, problem=f"{problem.name}: T({s:g})",
        ):
            rec.setdefault("nfev", rec["samples"])
            out.append(rec)
    return out
