"""The model fit of the tracker (nerf_edu.track.fit): its pieces against references (Rodrigues
against scipy, the box-constrained QP against scipy's bounded solver, the banded solve against
a dense one), and the whole fit recovering a known head from its exact projected landmarks —
on a synthetic morphable model (always) and on the ICT face model (with ../shared)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from nerf_edu.track.fit import (
    FitConfig,
    LandmarkModel,
    _band_solve,
    box_qp_sequence,
    fit_sequence,
    so3_exp,
    so3_log,
)
from nerf_edu.track.truth import synthetic_landmark_model, synthetic_landmarks

#: Priors that all but vanish: on exact landmarks the fit must then find the head itself.
WEAK = dict(identity_prior=1e-3, expression_prior=1e-3, expression_smoothness=0.0,
            rotation_smoothness=0.0, translation_smoothness=0.0, rounds=3, iterations=15)


@given(st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3))
def test_so3_exp_is_rodrigues_and_log_inverts_it(w):
    from scipy.spatial.transform import Rotation

    w = np.array(w)
    R = so3_exp(w)
    np.testing.assert_allclose(R, Rotation.from_rotvec(w).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(so3_exp(so3_log(R)), R, atol=1e-9)


def test_so3_log_near_a_half_turn():
    for axis in (np.array([1.0, 0, 0]), np.array([0.0, 0.6, 0.8])):
        R = so3_exp(axis * (np.pi - 1e-6))
        np.testing.assert_allclose(so3_exp(so3_log(R)), R, atol=1e-6)


@given(st.integers(1, 5), st.integers(1, 4), st.floats(0.0, 3.0), st.integers(0, 2**31 - 1))
def test_box_qp_sequence_matches_scipy(n, k, smoothness, seed):
    """The coordinate descent reaches the minimum that scipy's bounded least squares finds for
    the same problem written as ||A x − b||² with the smoothness as extra rows."""
    from scipy.optimize import lsq_linear

    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, k + 2, k))
    b = rng.normal(size=(n, k + 2)) + 0.5
    H = np.einsum("tai,taj->tij", A, A) + 1e-3 * np.eye(k)
    g = np.einsum("tai,ta->ti", A, b)
    x = box_qp_sequence(H, g, smoothness, np.zeros((n, k)), sweeps=3000, tol=1e-12)
    big = np.zeros((n * (k + 2) + n * k + max(n - 1, 0) * k, n * k))
    rhs = np.zeros(big.shape[0])
    r = 0
    for t in range(n):
        big[r: r + k + 2, t * k: (t + 1) * k] = A[t]
        rhs[r: r + k + 2] = b[t]
        r += k + 2
        big[r: r + k, t * k: (t + 1) * k] = np.sqrt(1e-3) * np.eye(k)
        r += k
    for t in range(1, n):  # ½λ‖x_t − x_{t−1}‖² ↔ rows √λ (x_t − x_{t−1}) of ½‖·‖²
        big[r: r + k, t * k: (t + 1) * k] = np.sqrt(smoothness) * np.eye(k)
        big[r: r + k, (t - 1) * k: t * k] = -np.sqrt(smoothness) * np.eye(k)
        r += k
    ref = lsq_linear(big, rhs, bounds=(0.0, 1.0), tol=1e-14, max_iter=5000).x.reshape(n, k)

    def cost(y):
        return 0.5 * np.sum((big @ y.ravel() - rhs) ** 2)

    assert cost(x) <= cost(ref) + 1e-7 * (1 + cost(ref))
    assert np.all((x >= 0) & (x <= 1))


def test_band_solve_is_the_dense_solve():
    rng = np.random.default_rng(0)
    n, m = 7, 5
    blocks = rng.normal(size=(n, m, m))
    blocks = np.einsum("tij,tkj->tik", blocks, blocks) + 5 * np.eye(m)
    coupling = rng.uniform(0.1, 1.0, size=(n - 1, m))
    dense = np.zeros((n * m, n * m))
    for t in range(n):
        dense[t * m:(t + 1) * m, t * m:(t + 1) * m] = blocks[t]
    for t in range(n - 1):
        idx = np.arange(m)
        dense[t * m + idx, (t + 1) * m + idx] = -coupling[t]
        dense[(t + 1) * m + idx, t * m + idx] = -coupling[t]
    rhs = rng.normal(size=(n * m, 3))
    np.testing.assert_allclose(_band_solve(blocks, coupling, rhs),
                               np.linalg.solve(dense, rhs), rtol=1e-10, atol=1e-12)


# --------------------------------------------------------------------------------------------
# The whole fit on a head whose every number is known
# --------------------------------------------------------------------------------------------


def synthetic_model(seed: int = 0) -> LandmarkModel:
    return synthetic_landmark_model(seed)


def synthetic_sequence(model, n, focal, seed=1, identity_scale=1.0):
    return synthetic_landmarks(model, n, focal, seed=seed, identity_scale=identity_scale)


def pose_errors(fit, truth) -> tuple[float, float]:
    """Largest rotation error (degrees) and largest translation error (mm) over the frames."""
    angle = np.linalg.norm(so3_log(fit.rotation @ np.swapaxes(truth["R"], 1, 2)), axis=-1)
    return (float(np.degrees(angle).max()),
            float(np.linalg.norm(fit.translation - truth["T"], axis=1).max() * 1e3))


def test_fit_recovers_a_synthetic_head_from_exact_landmarks():
    model = synthetic_model()
    u, centre, truth = synthetic_sequence(model, 12, focal=600.0)
    fit = fit_sequence(model, u, centre, FitConfig(focal=600.0, **WEAK))
    rot, trans = pose_errors(fit, truth)
    assert rot < 0.05 and trans < 0.1, (rot, trans)
    assert np.abs(fit.identity - truth["identity"]).max() < 0.02
    assert np.abs(fit.expression - truth["expression"]).max() < 0.01
    assert np.median(fit.error) < 0.01
    assert fit.history[-1]["cost"] <= fit.history[0]["cost"]


def test_fit_estimates_the_focal_length_from_perspective():
    """Unknown focal length: the perspective of a face at 0.6 m (its depth is a sixth of the
    distance) fixes it; starting 30 % off, the fit ends within 2 %."""
    model = synthetic_model()
    u, centre, truth = synthetic_sequence(model, 12, focal=600.0)
    fit = fit_sequence(model, u, centre, FitConfig(focal=None, focal_prior=780.0, focal_sigma=2.0,
                                                   **WEAK))
    assert abs(fit.focal / 600.0 - 1) < 0.02, fit.focal


def test_fit_keeps_expressions_in_their_box_and_rejects_nothing_finite():
    model = synthetic_model(seed=3)
    u, centre, truth = synthetic_sequence(model, 8, focal=500.0, seed=4)
    u = u + np.random.default_rng(0).normal(0.0, 1.0, u.shape)  # 1 px of noise
    fit = fit_sequence(model, u, centre, FitConfig(focal=500.0))
    assert np.all((fit.expression >= 0) & (fit.expression <= 1))
    assert np.isfinite(fit.residual).all()
    rot, trans = pose_errors(fit, truth)
    assert rot < 3.0 and trans < 15.0, (rot, trans)
    # the noise floor: the residual is about the noise (1 px per coordinate), not above it
    assert 0.5 < np.sqrt((fit.residual**2).mean()) < 1.3


@pytest.fixture(scope="module")
def ict(shared_data):
    from nerf_edu.avatar.ict import read_ict_model

    return read_ict_model(shared_data / "ict_face" / "ict_face_full.npz")


def ict_landmarks(ict) -> LandmarkModel:
    """The ICT model at its own 68 Multi-PIE landmarks (vertex ids: barycentric 1, 0, 0)."""
    from nerf_edu.track.correspond import LandmarkEmbedding

    tri_of = {}
    for t, corners in enumerate(ict.triangles):
        for k, v in enumerate(corners):
            tri_of.setdefault(int(v), (t, k))
    tri = np.array([tri_of[int(v)][0] for v in ict.landmarks68])
    bary = np.zeros((68, 3))
    bary[np.arange(68), [tri_of[int(v)][1] for v in ict.landmarks68]] = 1.0
    emb = LandmarkEmbedding(tri, bary, np.zeros(68), np.ones(68), 1)
    return LandmarkModel.from_embedding(ict, emb, n_identities=20)


def test_fit_recovers_an_ict_head_from_its_exact_landmarks(ict):
    """The ICT head (20 identity components, 53 expressions) at its 68 landmarks, projected
    exactly: pose within 0.1° and 0.5 mm, identity within 0.05, the expressions that move the
    landmarks within 0.02."""
    model = ict_landmarks(ict)
    u, centre, truth = synthetic_sequence(model, 10, focal=700.0, identity_scale=0.7)
    fit = fit_sequence(model, u, centre, FitConfig(focal=700.0, **WEAK))
    rot, trans = pose_errors(fit, truth)
    assert rot < 0.1 and trans < 0.5, (rot, trans)
    assert np.median(fit.error) < 0.01
    assert np.abs(fit.identity - truth["identity"]).max() < 0.05
    # expressions that move no landmark (eyeLook*, 68 points hold no iris) are unobservable:
    # check those that move one by at least 2 mm
    moving = np.linalg.norm(model.expression, axis=1).max(0) > 0.002
    assert np.abs(fit.expression - truth["expression"])[:, moving].max() < 0.02
