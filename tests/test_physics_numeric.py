"""solve_numeric converges to the reference, reports failures, and work_precision records them."""

import math

import numpy as np
import pytest

from nerf_edu.physics import (
    CLOSED_FORM,
    METHODS,
    Medium,
    SolverFailure,
    get_problem,
    relative_error,
    solve_exact,
    solve_numeric,
    work_precision,
)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("name", ["smooth", "piecewise"])
def test_numeric_converges_to_reference_as_rtol_shrinks(method, name):
    problem = get_problem(name)
    ref = problem.reference()
    errors = [relative_error(problem.numeric(method=method, rtol=r).value, ref)
              for r in (1e-3, 1e-6, 1e-9)]
    assert errors[-1] < 1e-6
    assert errors[-1] < errors[0] / 30, errors


@pytest.mark.parametrize("method", ["Radau", "BDF", "LSODA"])
def test_implicit_methods_solve_the_very_stiff_problem(method):
    problem = get_problem("stiff 1e6")
    r = problem.numeric(method=method, rtol=1e-6)
    assert r.success and r.njev >= 1
    assert relative_error(r.value, problem.reference()) < 1e-6
    assert r.nfev < 2000


def test_failed_solve_raises_or_is_flagged_never_a_silent_number():
    problem = get_problem("stiff 1e6")
    with pytest.raises(SolverFailure, match="gave up after 500"):
        problem.numeric(method="RK45", rtol=1e-6, max_nfev=500)
    r = problem.numeric(method="RK45", rtol=1e-6, max_nfev=500, on_failure="flag")
    assert not r.success and r.status == -2 and math.isnan(r.value) and r.nfev == 500
    r = problem.numeric(method="RK23", rtol=1e-6, max_seconds=0.0, on_failure="flag")
    assert r.status == -3 and math.isnan(r.value)


@pytest.mark.parametrize("method", ["RK45", "Radau"])
def test_scipy_failure_is_reported(method):
    # tau*Ie = 1e600 overflows float64: RK45's step size collapses (status -1), Radau's LU
    # meets infinities (status -5). Either way a failure, never a number.
    m = Medium(tau_a=1e300, I_e=1e300)
    with pytest.raises(SolverFailure, match="failed with status"):
        with np.errstate(all="ignore"):
            solve_numeric(m, 1.0, 0.0, method=method, rtol=1e-8, max_nfev=20_000)
    with np.errstate(all="ignore"):
        r = solve_numeric(m, 1.0, 0.0, method=method, on_failure="flag", max_nfev=20_000)
    assert r.status in (-1, -5) and math.isnan(r.value) and r.message


def test_restart_at_breaks_and_dense_output():
    problem = get_problem("piecewise")
    s_eval = np.linspace(0, 4, 9)
    r = problem.numeric(method="DOP853", rtol=1e-10, s_eval=s_eval, restart_at_breaks=True)
    exact = solve_exact(problem.medium, s_eval, problem.I0)
    assert np.allclose(r.s_eval, s_eval) and np.allclose(r.I_eval, exact, rtol=1e-8)
    ref = problem.reference()
    # Stepping across the jumps costs accuracy; restarting at them recovers it (it costs a few
    # more evaluations: every restart re-estimates the first step). Compared at rtol 1e-8: at
    # 1e-10 both runs sit at DOP853's floor of about 3e-12 (scipy 1.17: 4.6e-12 vs 2.8e-12).
    restarted = problem.numeric(method="DOP853", rtol=1e-8, restart_at_breaks=True)
    plain = problem.numeric(method="DOP853", rtol=1e-8)
    assert relative_error(restarted.value, ref) < relative_error(plain.value, ref) / 3


def test_bad_arguments_raise():
    m = Medium(tau_a=1.0)
    with pytest.raises(ValueError, match="method"):
        solve_numeric(m, 1.0, method="Euler")
    with pytest.raises(ValueError, match="s > s0"):
        solve_numeric(m, 0.0)
    with pytest.raises(ValueError, match="I0"):
        solve_numeric(m, 1.0, -1.0)


def test_work_precision_records():
    problems = [get_problem("I0 = 0"), get_problem("stiff 1e6")]
    recs = work_precision(problems, [CLOSED_FORM, "RK45", "Radau"], [1e-4, 1e-8],
                          max_nfev=2000, show_progress=False)
    assert len(recs) == 2 * (1 + 2 * 2)
    for r in recs:
        assert {"problem", "method", "rtol", "seconds", "nfev", "status"} <= set(r)
    gave_up = [r for r in recs if r["problem"] == "stiff 1e6" and r["method"] == "RK45"]
    assert len(gave_up) == 2
    assert all(r["status"] == -2 and r["error"] is None and "gave up" in r["message"]
               for r in gave_up)
    ok = [r for r in recs if r["status"] == 0]
    assert all(r["error"] < 1e-3 for r in ok)
    assert all(r["error"] <= 1e-12 for r in recs if r["method"] == CLOSED_FORM)
