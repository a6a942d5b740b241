r"""Closed-form solutions of the transfer equation, written to stay accurate in float64.

With the chosen terms the equation is linear, :math:`I' = -\kappa(s) I + q(s)`, where
:math:`\kappa` is the extinction of the included attenuation terms and :math:`q` the included
sources. On a homogeneous slab of thickness :math:`\delta`, with optical depth
:math:`x = \kappa\delta`,

.. math::
    I(\delta) = I_0\,e^{-x} + q\,\delta\,\varphi(x), \qquad
    \varphi(x) = \frac{1 - e^{-x}}{x} = \frac{-\operatorname{expm1}(-x)}{x},\quad \varphi(0) = 1 .

Every term is non-negative, so nothing cancels; ``expm1`` keeps :math:`1 - e^{-x}` exact for
tiny :math:`x` and :math:`q\delta\varphi(x) \to q/\kappa` for huge :math:`x`. The same formula
covers absorption only (:math:`q = 0`), emission only (:math:`\kappa = 0`), absorption +
emission and the full equation. Piecewise-constant media chain it slab by slab. For varying
media it applies when the optical depth :math:`D = \int\kappa\,ds` is known
(:class:`~nerf_edu.physics.Varying` with ``integral``) and the source function is constant.

>>> m = Medium(tau_a=1.0, I_e=2.0)
>>> round(float(solve_exact(m, 1.0, I0=0.5)), 12)   # 2 + (0.5 - 2) e^{-1}
1.448180838243
"""

from __future__ import annotations

from collections.abc import Sequence
from math import exp as _exp
from math import expm1 as _expm1
from math import inf as _INF

import numpy as np

from .medium import COEFFICIENTS, Medium, Piecewise, Varying, evaluate
from .terms import TERMS, check_terms

__all__ = [
    "optical_depth",
    "phi",
    "segment_solution",
    "segment_solution_naive",
    "solve_exact",
    "source_structure",
    "transmittance",
]

_EXTINCTION = {"absorption": "tau_a", "out_scattering": "tau_s"}
_SOURCE = {"emission": ("tau_a", "I_e"), "in_scattering": ("tau_s", "I_s")}
_NINF = -_INF


def phi(x):
    r""":math:`\varphi(x) = (1 - e^{-x})/x`, with :math:`\varphi(0) = 1`; accurate for all
    :math:`x \ge 0` (shape of ``x``).

    >>> phi(np.array([0.0, 1e-12, 1e6])).tolist()
    [1.0, 0.9999999999995, 1e-06]
    """
    x = np.asarray(x, dtype=float)
    safe = np.where(x > 0, x, 1.0)
    return np.where(x > 0, -np.expm1(-safe) / safe, 1.0)


def segment_solution(I0, kappa, q, delta):
    r""":math:`I(\delta) = I_0 e^{-\kappa\delta} + q\,\delta\,\varphi(\kappa\delta)` — the exact
    solution of :math:`I' = -\kappa I + q` on a homogeneous slab (broadcasting arrays).

    >>> float(segment_solution(1.0, 0.0, 2.0, 3.0))   # emission only: I0 + q delta
    7.0
    """
    x = np.asarray(kappa, dtype=float) * delta
    return I0 * np.exp(-x) + q * delta * phi(x)


def segment_solution_naive(I0, kappa, q, delta):
    r"""The textbook form :math:`S + (I_0 - S)e^{-\kappa\delta}`, :math:`S = q/\kappa` — kept
    only to show what goes wrong: NaN without extinction (:math:`\kappa = 0`), and for
    :math:`I_0 = 0` and tiny :math:`\kappa\delta` the digits of :math:`1 - e^{-x}` cancel.

    >>> float(segment_solution_naive(0.0, 1e-12, 2e-12, 1.0))   # exact: 1.999999999999e-12
    1.999955756559757e-12
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        S = np.asarray(q, dtype=float) / kappa
        return S + (I0 - S) * np.exp(-np.asarray(kappa, dtype=float) * delta)


def _kappa_q(medium: Medium, terms: tuple[str, ...], s):
    kappa = np.zeros(np.shape(s))
    q = np.zeros(np.shape(s))
    for term, key in _EXTINCTION.items():
        if term in terms:
            kappa = kappa + evaluate(medium.coefficient(key), s)
    for term, (key, src) in _SOURCE.items():
        if term in terms:
            q = q + evaluate(medium.coefficient(key), s) * evaluate(medium.coefficient(src), s)
    return kappa, q


def _is_zero(c) -> bool:
    return isinstance(c, float) and c == 0.0


def source_structure(medium: Medium, terms: Sequence[str] = TERMS):
    r"""How the chosen terms of a medium with varying coefficients combine, for the closed form.

    Returns ``(extinction, S)``: the coefficient names in :math:`\kappa` and the constant source
    function :math:`S` with :math:`q(s) = S\,\kappa(s)` (``S = 0`` for pure attenuation), or
    ``(extinction, None)`` when :math:`q` is not a constant multiple of :math:`\kappa`.

    >>> source_structure(Medium(tau_a=lambda s: s, I_e=2.0), ("absorption", "emission"))
    (('tau_a',), 2.0)
    """
    terms = check_terms(terms)
    c = medium.coefficient
    ext = tuple(k for t, k in _EXTINCTION.items() if t in terms and not _is_zero(c(k)))
    src = {
        k: c(v)
        for t, (k, v) in _SOURCE.items()
        if t in terms and not _is_zero(c(k)) and not _is_zero(c(v))
    }
    if not src:
        return ext, 0.0
    values = list(src.values())
    if set(src) == set(ext) and all(isinstance(v, float) and v == values[0] for v in values):
        return ext, values[0]
    return ext, None


def optical_depth(medium: Medium, s, *, s0: float = 0.0, terms: Sequence[str] = TERMS):
    r""":math:`D(s_0, s) = \int_{s_0}^{s}\kappa(u)\,du`, exact for numbers, :class:`Piecewise`
    and :class:`Varying` profiles with an ``integral``; ``s`` float or array (...,).

    >>> float(optical_depth(Medium.piecewise([0, 1, 3], tau_a=[1.0, 5.0]), 2.0))
    6.0
    """
    terms = check_terms(terms)
    s_arr = np.asarray(s, dtype=float)
    total = np.zeros(s_arr.shape)
    for term, key in _EXTINCTION.items():
        c = medium.coefficient(key)
        if term not in terms or _is_zero(c):
            continue
        if isinstance(c, float):
            total = total + c * (s_arr - s0)
        elif isinstance(c, Piecewise):
            total = total + _piecewise_integral(c, s_arr) - _piecewise_integral(c, np.asarray(s0))
        elif isinstance(c, Varying) and c.integral is not None:
            total = total + (np.asarray(c.integral(s_arr), float) - float(c.integral(s0)))
        else:
            raise ValueError(
                f"optical_depth: '{key}' is a callable without a known integral; wrap it as "
                "Varying(f, integral=F) or use solve_numeric"
            )
    return total


def _piecewise_integral(p: Piecewise, s):
    """:math:`\\int_{e_0}^{s} p`, exact sum of the full slabs plus the partial one."""
    widths = np.diff(p.edges)
    cum = np.concatenate([[0.0], np.cumsum(p.values * widths)])
    k = np.clip(np.searchsorted(p.edges, s, side="right") - 1, 0, p.values.size - 1)
    return cum[k] + p.values[k] * (s - p.edges[k])


def transmittance(medium: Medium, s, *, s0: float = 0.0, terms: Sequence[str] = TERMS):
    r""":math:`T(s_0, s) = \exp(-\int_{s_0}^{s}\tau_t\,du)` — the fraction of light that crosses
    the medium without being absorbed or scattered away; in [0, 1], non-increasing in ``s``.

    >>> round(float(transmittance(Medium(tau_a=1.0, tau_s=1.0), 0.5)), 12)
    0.367879441171
    """
    return np.exp(-optical_depth(medium, s, s0=s0, terms=terms))


def solve_exact(
    medium: Medium,
    s,
    I0: float = 0.0,
    *,
    s0: float = 0.0,
    terms: Sequence[str] = TERMS,
):
    r"""Exact :math:`I(s)` for the chosen ``terms``, starting from :math:`I(s_0) = I_0`.

    Args:
        medium: the medium; numbers and :class:`Piecewise` always work, varying coefficients when
            the closed form exists (see the module docstring), else a ValueError says so.
        s: end point(s), float or array of shape (...,), each ``>= s0``.
        I0: radiance entering the medium at ``s0`` (>= 0, finite).
        terms: a subset of :data:`TERMS` or a key of :data:`MODELS`.

    Returns:
        float for scalar ``s``, else an array of the shape of ``s``.

    A float ``s`` on a medium whose coefficients are all numbers takes a scalar fast path,
    about 150 times cheaper (under a microsecond a call): the same operations on Python floats
    instead of numpy arrays, the same result and the same errors.

    >>> m = Medium.piecewise([0, 1, 2], tau_a=[1.0, 1e6], I_e=[0.0, 3.0])
    >>> float(solve_exact(m, 2.0, I0=1.0))   # the optically thick slab forgets I0
    3.0
    """
    # Fast path: a float s on a homogeneous medium, the call a benchmark or a per-ray loop makes.
    # The same operations as the array path (_kappa_q, segment_solution, phi) in the same order,
    # on Python floats with math.exp/math.expm1, and only the checks that can fail here, with the
    # array path's messages in its order. It is inline (no helper call) because a call is a
    # sizeable part of its ~1 µs (so are the lookups of math.exp & co: module aliases); tests
    # compare it with _solve_general bit for bit.
    if type(s) is float and type(I0) is float and type(s0) is float:
        try:
            ta = medium.tau_a
            ts = medium.tau_s
            ie = medium.I_e
            i_s = medium.I_s
        except AttributeError:  # not a Medium: the array path says what is wrong
            ta = None
        if type(ta) is float and type(ts) is float and type(ie) is float and type(i_s) is float:
            if terms is TERMS:
                flags = None
            else:
                try:
                    flags = _TERM_FLAGS[terms]
                except (KeyError, TypeError):  # not cached yet, or unhashable (a list)
                    flags = _term_flags(terms)
            # finite I0 >= 0 and finite s0 <= s (every comparison with NaN is False)
            if not (0.0 <= I0 < _INF and _NINF < s0 <= s < _INF):
                _refuse_scalar(I0, s, s0)
            if flags is None:  # all four terms: _kappa_q's sums, unrolled
                kappa = 0.0 + ta + ts
                q = 0.0 + ta * ie + ts * i_s
            else:
                absorption, out_scattering, emission, in_scattering = flags
                kappa = 0.0
                if absorption:
                    kappa = kappa + ta
                if out_scattering:
                    kappa = kappa + ts
                q = 0.0
                if emission:
                    q = q + ta * ie
                if in_scattering:
                    q = q + ts * i_s
            delta = s - s0
            x = kappa * delta
            minus_x = -x
            ph = -_expm1(minus_x) / x if x > 0.0 else 1.0
            return I0 * _exp(minus_x) + q * delta * ph
    elif _scalar_like(s) and _scalar_like(I0) and _scalar_like(s0) and _homogeneous(medium):
        # An int, numpy scalar or 0-d array: the array path reads it as this float.
        try:
            return solve_exact(medium, float(s), float(I0), s0=float(s0), terms=terms)
        except ValueError:
            pass  # bad input: the array path raises the error, naming the values as given
    return _solve_general(medium, s, I0, s0, terms)


def _solve_general(medium: Medium, s, I0, s0, terms):
    """:func:`solve_exact` for every input: arrays, piecewise and varying media."""
    terms = check_terms(terms)
    if not (np.isfinite(I0) and I0 >= 0):
        raise ValueError(f"solve_exact: I0 must be finite and >= 0, got {I0!r}")
    s_arr = np.asarray(s, dtype=float)
    if s_arr.size and (not np.all(np.isfinite(s_arr)) or np.min(s_arr) < s0):
        raise ValueError(f"solve_exact: every s must be finite and >= s0 = {s0}")
    s_max = float(np.max(s_arr)) if s_arr.size else s0
    medium.check(s0, s_max)

    if medium.is_piecewise_constant:
        out = _solve_piecewise(medium, terms, s_arr, float(I0), s0)
    else:
        ext, S = source_structure(medium, terms)
        if S is None:
            raise ValueError(
                "solve_exact: no closed form for this medium — the sources are not a constant "
                "multiple of the extinction (q = S·κ); use solve_numeric"
            )
        if not ext and S == 0.0:
            out = np.full(s_arr.shape, float(I0))
        elif not ext:
            raise ValueError("solve_exact: emission without extinction needs ∫τ; use solve_numeric")
        else:
            D = optical_depth(medium, s_arr, s0=s0, terms=terms)
            out = I0 * np.exp(-D) - S * np.expm1(-D)
    return float(out) if np.ndim(out) == 0 else out


def _solve_piecewise(medium: Medium, terms, s_arr, I0: float, s0: float):
    """Chain :func:`segment_solution` over the slabs between ``s0`` and the queries."""
    s_max = float(np.max(s_arr)) if s_arr.size else s0
    interior = medium.breaks[(medium.breaks > s0) & (medium.breaks < s_max)]
    starts = np.concatenate([[s0], interior])
    ends = np.concatenate([interior, [s_max]])
    # The coefficients of each slab, read at its midpoint (no edge ambiguity).
    kappa, q = _kappa_q(medium, terms, 0.5 * (starts + ends))
    I_start = np.empty(starts.size)
    I_start[0] = I0
    for k in range(starts.size - 1):
        I_start[k + 1] = segment_solution(I_start[k], kappa[k], q[k], ends[k] - starts[k])
    k = np.clip(np.searchsorted(starts, s_arr, side="right") - 1, 0, starts.size - 1)
    return segment_solution(I_start[k], kappa[k], q[k], s_arr - starts[k])


# --------------------------------------------------------------------------------------------
# Helpers of the scalar fast path in solve_exact.

# Validated terms -> (absorption, out_scattering, emission, in_scattering) flags. Bounded, so
# that a caller inventing ever new (valid) tuples cannot grow it without limit.
_TERM_FLAGS: dict = {}
_TERM_FLAGS_MAX = 256


def _term_flags(terms) -> tuple[bool, bool, bool, bool]:
    """:func:`check_terms` (same errors) as the four flags the fast path needs; cached for
    tuples and model names, recomputed for anything else (lists)."""
    checked = check_terms(terms)
    flags = tuple(t in checked for t in ("absorption", "out_scattering", "emission",
                                         "in_scattering"))
    # Only tuples and strings: a valid one holds only strings, so it is hashable, and it cannot
    # change (a generator or a set could be hashable and still mean something else next time).
    if type(terms) in (tuple, str) and len(_TERM_FLAGS) < _TERM_FLAGS_MAX:
        _TERM_FLAGS[terms] = flags
    return flags


def _refuse_scalar(I0: float, s: float, s0: float) -> None:
    """The fast path's input checks, one by one in the array path's order, with its messages
    (the last one is what :meth:`Medium.check` refuses for a medium of numbers)."""
    if not (I0 >= 0.0 and I0 != _INF):
        raise ValueError(f"solve_exact: I0 must be finite and >= 0, got {I0!r}")
    if s < s0 or not _NINF < s < _INF:
        raise ValueError(f"solve_exact: every s must be finite and >= s0 = {s0}")
    raise ValueError(f"need finite s0 <= s, got s0={s0!r}, s={s!r}")


def _homogeneous(medium) -> bool:
    """True when the four coefficients are numbers (what the fast path computes with)."""
    return all(type(getattr(medium, k, None)) is float for k in COEFFICIENTS)


def _scalar_like(x) -> bool:
    """A real number that ``np.asarray(x, dtype=float)`` reads as ``float(x)``: an int (not a
    bool; below 1e300, so float() cannot overflow), a numpy real scalar or a 0-d real array."""
    if isinstance(x, bool | np.bool_):
        return False
    if isinstance(x, int):
        return -1e300 < x < 1e300
    if isinstance(x, float | np.integer | np.floating):
        return True
    return isinstance(x, np.ndarray) and x.ndim == 0 and x.dtype.kind in "fiu"
