"""solve_exact against the mpmath reference (≤ 1e-12 relative) on every problem and extreme case;
its scalar fast path against its array path; the benchmark's closed-form-vs-solver comparison."""

import math
import struct

import mpmath
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nerf_edu.bench import ode as bench_ode
from nerf_edu.physics import (
    MODELS,
    TERMS,
    Medium,
    Piecewise,
    Varying,
    extreme_cases,
    get_problem,
    optical_depth,
    phi,
    reference_solution,
    relative_error,
    solve_exact,
    standard_problems,
    transmittance,
    work_precision,
)
from nerf_edu.physics import exact as exact_module
from nerf_edu.physics.terms import check_terms

TINY = np.finfo(float).tiny
PROBLEMS = standard_problems() + extreme_cases()


@pytest.mark.parametrize("problem", PROBLEMS, ids=lambda p: p.name)
def test_solve_exact_matches_mpmath(problem):
    value = problem.exact()
    ref = problem.reference(dps=40)
    if abs(ref) < TINY:
        # The true value is below float64's smallest normal number (e.g. exp(-1e6)): the
        # right float64 answer is an underflow to (almost) zero, not a relative match.
        assert 0.0 <= value < TINY
    else:
        assert relative_error(value, ref) <= 1e-12, (value, ref)


@pytest.mark.parametrize("model", list(MODELS))
def test_every_model_matches_mpmath(model):
    m = Medium(tau_a=0.7, tau_s=1.3, I_e=2.0, I_s=0.4)
    for s in (1e-9, 0.3, 4.0, 80.0):
        ref = reference_solution(m, s, 0.9, terms=MODELS[model])
        assert relative_error(solve_exact(m, s, 0.9, terms=MODELS[model]), ref) <= 1e-12


def test_reference_itself_agrees_with_an_independent_ode_integration():
    # mpmath's Taylor-series ODE solver on a mild problem: checks the reference's formula.
    m = Medium(tau_a=0.8, tau_s=0.3, I_e=2.0, I_s=0.5)
    with mpmath.workdps(25):
        sol = mpmath.odefun(lambda s, I: -1.1 * I + mpmath.mpf(0.8) * 2 + mpmath.mpf(0.3) * 0.5,
                            0, mpmath.mpf(0.25))
        ode = sol(mpmath.mpf(0.5))
    # 0.8*2 + 0.3*0.5 in mpmath equals the float medium up to float rounding of 0.8, 0.3
    assert abs(ode - reference_solution(m, 0.5, 0.25)) < 1e-15


def test_phi_small_and_large():
    assert phi(0.0) == 1.0
    assert phi(1e-300) == 1.0
    assert float(phi(1e-8)) == pytest.approx(1 - 5e-9, rel=1e-15)
    assert float(phi(1e20)) == 1e-20


def test_variable_absorption_with_known_optical_depth():
    # tau(s) = 2 s, D = s^2: pure attenuation I = I0 exp(-s^2).
    m = Medium(tau_a=Varying(lambda s: 2 * s, integral=lambda s: s * s))
    s = np.array([0.0, 0.5, 1.0, 3.0])
    assert np.allclose(solve_exact(m, s, 2.0), 2.0 * np.exp(-(s**2)), rtol=1e-15, atol=0)
    assert np.allclose(optical_depth(m, s), s**2, rtol=0, atol=0)
    ref = reference_solution(m, 3.0, 2.0, mp_coefficients={"tau_a": lambda u: 2 * u})
    assert relative_error(float(solve_exact(m, 3.0, 2.0)), ref) <= 1e-12


def test_no_closed_form_is_refused_not_guessed():
    m = Medium(tau_a=lambda s: 1 + s, I_e=lambda s: s)
    with pytest.raises(ValueError, match="solve_numeric"):
        solve_exact(m, 1.0, 0.0)


def test_piecewise_transmittance_is_product_of_slabs():
    m = Medium.piecewise([0, 1, 3, 3.5], tau_a=[1.0, 0.5, 4.0], tau_s=[0.0, 0.5, 2.0])
    T = transmittance(m, 3.5)
    assert T == pytest.approx(math.exp(-1.0) * math.exp(-2.0) * math.exp(-3.0), rel=1e-15)


def test_array_queries_match_scalar_queries():
    m = standard_problems()[3].medium
    s = np.linspace(0, 4, 41)
    vec = solve_exact(m, s, 1.0)
    assert vec.shape == s.shape
    assert np.array_equal(vec, [solve_exact(m, float(x), 1.0) for x in s])


# --------------------------------------------------------------------------------------------
# The scalar fast path of solve_exact (float s on a medium of numbers) against the array path.

MAX = float(np.finfo(float).max)  # a Python float: np.float64 would take another path
nonneg = st.one_of(
    st.sampled_from([0.0, 5e-324, float(TINY), 1e-300, 1e-12, 1.0, 1e12, 1e300, MAX]),
    st.floats(0.0, MAX, allow_nan=False, allow_infinity=False),
)
terms_st = st.one_of(
    st.sampled_from([TERMS, *MODELS.values(), *MODELS]),                  # tuples, model names
    st.lists(st.sampled_from(TERMS), min_size=1, max_size=4, unique=True),  # lists
    st.lists(st.sampled_from(TERMS), min_size=1, max_size=4).map(tuple),    # repeats, any order
)


def _array_path(medium, s, I0, s0=0.0, terms=TERMS):
    with np.errstate(all="ignore"):  # numpy warns on overflow to inf/nan; the fast path cannot
        return exact_module._solve_general(medium, s, I0, s0, terms)


def _optical_depth(medium, s, s0, terms):
    t = check_terms(terms)
    kappa = ("absorption" in t) * medium.tau_a + ("out_scattering" in t) * medium.tau_s
    return kappa * (s - s0)


def assert_same_float(fast, slow, x):
    """Bit for bit where numpy's exp/expm1 are libm's at -x (numpy builds without SIMD exp);
    where they are not (numpy's AVX-512 exp can differ by an ulp), within 2 ulps."""
    assert type(fast) is float
    if math.isnan(slow):
        assert math.isnan(fast)
        return
    with np.errstate(all="ignore"):
        same_libm = (math.isnan(x) or math.exp(-x) == float(np.exp(-x))
                     and (x <= 0 or math.expm1(-x) == float(np.expm1(-x))))
    if same_libm:
        assert struct.pack("<d", fast) == struct.pack("<d", slow), (fast, slow)
    else:
        assert abs(fast - slow) <= 2 * math.ulp(slow), (fast, slow)


@settings(max_examples=400, deadline=None)
@given(nonneg, nonneg, nonneg, nonneg, nonneg, nonneg,
       st.floats(-1e300, 1e300, allow_nan=False), terms_st)
def test_fast_path_equals_array_path(ta, ts, ie, i_s, I0, delta, s0, terms):
    m = Medium(tau_a=ta, tau_s=ts, I_e=ie, I_s=i_s)
    s = s0 + delta
    if not math.isfinite(s):
        s = MAX
    fast = solve_exact(m, s, I0, s0=s0, terms=terms)
    assert_same_float(fast, _array_path(m, s, I0, s0, terms), _optical_depth(m, s, s0, terms))


EXTREMES = [  # (medium, s, I0, s0)
    (Medium(I_e=2.0, I_s=1.0), 3.0, 0.7, 0.0),                      # kappa = 0
    (Medium(tau_a=1e-300, I_e=2.0), 1.0, 0.0, 0.0),                 # kappa*delta = 1e-300
    (Medium(tau_a=1e-150, tau_s=1e-150, I_s=3.0), 1e-150, 1.0, 0.0),  # x = 2e-300
    (Medium(tau_a=1e300, I_e=2.0), 1.0, 1.0, 0.0),                  # x = 1e300
    (Medium(tau_a=1e300, tau_s=1e300, I_e=1e300), 1e300, 1.0, 0.0),  # x = inf, q*delta = inf
    (Medium(tau_a=MAX, tau_s=MAX), 1.0, 1.0, 0.0),                  # kappa = inf
    (Medium(tau_a=MAX, tau_s=MAX), 0.0, 1.0, 0.0),                  # inf * 0 = nan
    (Medium(tau_a=2.0), 1.0, 1e30, 0.0),                            # q = 0
    (Medium(tau_a=0.25, I_e=2.0), 1e12, 1.0, 0.0),                  # huge s
    (Medium(tau_a=1e-12, I_e=2.0), 1e300, 1.0, -1e300),             # huge delta
    (Medium(tau_a=1.0, I_e=2.0), MAX, 1.0, -MAX),                   # s - s0 = inf
    (Medium(tau_a=1.0, I_e=2.0), 5.0, 1.0, 5.0),                    # delta = 0
    (Medium(tau_a=1.0, I_e=2.0), 1.0, MAX, 0.0),
    (Medium(tau_a=5e-324, I_e=MAX), MAX, 0.0, 0.0),                 # subnormal kappa
]


@pytest.mark.parametrize("medium, s, I0, s0", EXTREMES)
@pytest.mark.parametrize("model", list(MODELS))
def test_fast_path_equals_array_path_at_the_extremes(medium, s, I0, s0, model):
    fast = solve_exact(medium, s, I0, s0=s0, terms=model)
    slow = _array_path(medium, s, I0, s0, model)
    assert_same_float(fast, slow, _optical_depth(medium, s, s0, model))


@pytest.mark.parametrize("problem", [p for p in PROBLEMS if exact_module._homogeneous(p.medium)],
                         ids=lambda p: p.name)
def test_fast_path_equals_array_path_on_the_problems(problem):
    fast = problem.exact()
    slow = _array_path(problem.medium, problem.s, problem.I0, 0.0, problem.terms)
    assert_same_float(fast, slow, _optical_depth(problem.medium, problem.s, 0.0, problem.terms))


@pytest.mark.parametrize("convert", [int, np.float64, np.float32, np.int64, np.array],
                         ids=["int", "float64", "float32", "int64", "0-d array"])
def test_other_scalars_give_the_array_paths_float(convert):
    m = Medium(tau_a=0.7, tau_s=1.3, I_e=2.0, I_s=0.4)
    for s, I0, s0 in [(3, 1, 0), (2, 0, 1), (7, 5, 2)]:
        got = solve_exact(m, convert(s), convert(I0), s0=convert(s0))
        assert type(got) is float
        assert got == _array_path(m, convert(s), convert(I0), convert(s0))


def _refuse(*args, **kwargs):
    raise AssertionError("the array path was taken")


def test_scalar_calls_on_numbers_take_the_fast_path(monkeypatch):
    m = Medium(tau_a=0.7, tau_s=1.3, I_e=2.0, I_s=0.4)
    want = {k: _array_path(m, 2.5, 0.3, 0.5, t) for k, t in [("all", TERMS), *MODELS.items()]}
    monkeypatch.setattr(exact_module, "_solve_general", _refuse)
    assert solve_exact(m, 2.5, 0.3, s0=0.5) == want["all"]
    for name, terms in MODELS.items():
        assert solve_exact(m, 2.5, 0.3, s0=0.5, terms=terms) == want[name]
        assert solve_exact(m, 2.5, 0.3, s0=0.5, terms=name) == want[name]
        assert solve_exact(m, 2.5, 0.3, s0=0.5, terms=list(terms)) == want[name]
    assert solve_exact(m, np.float64(2.5), np.array(0.3), s0=np.float32(0.5)) == want["all"]
    # ... and everything else still goes the array way
    calls = [
        lambda: solve_exact(m, np.array([2.5]), 0.3),
        lambda: solve_exact(m, [2.5], 0.3),
        lambda: solve_exact(Medium.piecewise([0, 1, 3], tau_a=[1.0, 2.0]), 2.5, 0.3),
        lambda: solve_exact(Medium(tau_a=Piecewise([0, 3], [1.0])), 2.5, 0.3),
        lambda: solve_exact(Medium(tau_a=Varying(lambda s: 2 * s, integral=lambda s: s * s)),
                            2.5, 0.3),
        lambda: solve_exact(m, True, 0.3),
    ]
    for call in calls:
        with pytest.raises(AssertionError, match="array path"):
            call()


BAD = [  # keyword arguments of solve_exact on a homogeneous medium, each refused
    {"I0": -1.0}, {"I0": math.nan}, {"I0": math.inf}, {"I0": -math.inf}, {"I0": -5e-324},
    {"s": math.nan}, {"s": math.inf}, {"s": -math.inf}, {"s": 0.5, "s0": 1.0},
    {"s": -1.0}, {"s0": math.nan}, {"s0": -math.inf}, {"s0": math.inf},
    {"terms": ("bogus",)}, {"terms": ()}, {"terms": "no such model"},
    {"terms": ["absorption", "nope"]}, {"terms": ("absorption", ["x"])},
    # several at once: the array path's order (terms, I0, s, s0) decides the message
    {"terms": ("bogus",), "I0": -1.0}, {"I0": math.nan, "s": math.nan},
    {"s": math.nan, "s0": math.nan}, {"s": 0.5, "s0": math.inf},
]


@pytest.mark.parametrize("bad", BAD, ids=repr)
def test_fast_path_refuses_bad_input_with_the_array_paths_message(bad, monkeypatch):
    m = Medium(tau_a=1.0, I_e=2.0)
    args = {"s": 1.0, "I0": 0.5, "s0": 0.0, "terms": TERMS, **bad}
    with pytest.raises(ValueError) as array_err:
        exact_module._solve_general(m, args["s"], args["I0"], args["s0"], args["terms"])
    monkeypatch.setattr(exact_module, "_solve_general", _refuse)
    for _ in range(2):  # the second time the terms' check could come from the cache
        with pytest.raises(ValueError) as fast_err:
            solve_exact(m, args["s"], args["I0"], s0=args["s0"], terms=args["terms"])
        assert str(fast_err.value) == str(array_err.value)


@pytest.mark.parametrize("bad", [{"I0": np.float64(-1.0)}, {"I0": -1}, {"I0": np.array(np.nan)},
                                 {"s": np.float32(np.inf)}, {"s": 0, "s0": 1},
                                 {"s0": np.float64(np.nan)}], ids=repr)
def test_other_scalars_refused_name_the_value_as_given(bad):
    m = Medium(tau_a=1.0, I_e=2.0)
    args = {"s": 1.0, "I0": 0.5, "s0": 0.0, **bad}
    with pytest.raises(ValueError) as array_err:
        exact_module._solve_general(m, args["s"], args["I0"], args["s0"], TERMS)
    with pytest.raises(ValueError) as err:
        solve_exact(m, args["s"], args["I0"], s0=args["s0"])
    assert str(err.value) == str(array_err.value)


def test_terms_cache_holds_only_tuples_and_names_and_is_bounded(monkeypatch):
    monkeypatch.setattr(exact_module, "_TERM_FLAGS", {})
    m = Medium(tau_a=1.0, I_e=2.0)
    solve_exact(m, 1.0, 0.5, terms=["absorption"])
    solve_exact(m, 1.0, 0.5, terms=iter(["absorption"]))
    assert exact_module._TERM_FLAGS == {}
    solve_exact(m, 1.0, 0.5, terms=("absorption", "emission"))
    solve_exact(m, 1.0, 0.5, terms="full")
    assert exact_module._TERM_FLAGS == {("absorption", "emission"): (True, False, True, False),
                                        "full": (True, True, True, True)}
    for n in range(1, 2 * exact_module._TERM_FLAGS_MAX):
        solve_exact(m, 1.0, 0.5, terms=("absorption",) * n)
    assert len(exact_module._TERM_FLAGS) == exact_module._TERM_FLAGS_MAX


# --------------------------------------------------------------------------------------------
# The benchmark's comparison: closed form per call against the fastest solver at error <= 1e-12.
# (Only what can be checked without trusting a clock: which rows, which solver, the arithmetic.)


def test_constant_problems_are_the_homogeneous_ones():
    assert bench_ode.constant_problems() == ["stiff 1e4", "stiff 1e6"]


def test_closed_form_is_timed_per_call_and_compared_at_matched_error():
    problem = get_problem("stiff 1e4")
    records = work_precision([problem], ["closed form", "RK23", "LSODA"], [1e-3, 1e-6],
                             max_nfev=bench_ode.MAX_NFEV, show_progress=False)
    closed = [r for r in records if r["method"] == "closed form"]
    assert len(closed) == 1 and closed[0]["error"] <= bench_ode.MATCHED_ERROR
    assert closed[0]["calls"] > 1 and 0 < closed[0]["seconds"]
    (row,) = bench_ode.speedups(records)
    assert set(row) == set(bench_ode.SPEEDUP_COLUMNS)
    assert row["problem"] == "stiff 1e4" and row["closed_form_error"] == closed[0]["error"]
    # RK23 does not get to 1e-12 at these tolerances; LSODA does at both
    hits = [r for r in records if r["method"] != "closed form" and r["error"] is not None
            and r["error"] <= bench_ode.MATCHED_ERROR]
    assert {r["method"] for r in hits} == {"LSODA"}
    best = min(hits, key=lambda r: r["seconds"])
    assert (row["solver"], row["solver_rtol"], row["solver_error"]) == \
        ("LSODA", best["rtol"], best["error"])
    assert row["speedup"] == pytest.approx(best["seconds"] / closed[0]["seconds"], rel=1e-12)
    assert row["solver_us"] == pytest.approx(best["seconds"] * 1e6, rel=1e-12)


def test_speedup_without_a_solver_that_accurate_is_none():
    records = [
        {"problem": "p", "method": "closed form", "seconds": 1e-6, "error": 1e-16},
        {"problem": "p", "method": "RK45", "seconds": 1e-3, "error": 1e-9},
        {"problem": "p", "method": "LSODA", "seconds": 1e-3, "error": None},
        {"problem": "q", "method": "LSODA", "seconds": 1e-3, "error": 1e-16},  # no closed form
    ]
    (row,) = bench_ode.speedups(records, problems=["p", "q"])
    assert row["problem"] == "p" and row["solver"] is None and row["speedup"] is None
