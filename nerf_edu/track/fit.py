r"""Fitting the ICT face model to a sequence of 2-D landmarks: camera, poses, identity, expressions.

**The model of a landmark.** Landmark :math:`l` sits at a fixed place on the mesh (a triangle
and barycentric coordinates, :mod:`nerf_edu.track.correspond`), so its position in the model's
space is linear in the identity weights :math:`\boldsymbol\beta` (one set for the sequence) and
the expression weights :math:`\mathbf e_t` of frame :math:`t`:

.. math:: \mathbf x_{tl} = \bar{\mathbf x}_l + B_l\boldsymbol\beta + E_l\mathbf e_t,

with :math:`B_l` (3 × N) and :math:`E_l` (3 × K) the barycentric mixes of the model's shapes at
its corners. A rigid pose :math:`(R_t, \mathbf T_t)` takes it into the camera (OpenCV axes: x
right, y down, z forward) and a pinhole of focal length :math:`f` (pixels) and principal point
:math:`\mathbf c` projects it:

.. math:: \mathbf X_{tl} = R_t\mathbf x_{tl} + \mathbf T_t,\qquad
    \pi(\mathbf X) = f\,(X/Z,\; Y/Z) + \mathbf c .

**The objective** is a regularised, robust least squares in pixels over all frames:

.. math::
    E = \sum_{t,l} w_{tl}\,\lVert \pi(\mathbf X_{tl}) - \mathbf u_{tl}\rVert^2
        + \kappa_\beta\lVert\boldsymbol\beta\rVert^2
        + \kappa_e\sum_t\lVert\mathbf e_t\rVert^2
        + \lambda_e\sum_t\lVert\mathbf e_t - \mathbf e_{t-1}\rVert^2
        + \lambda_R\sum_t\lVert\log R_tR_{t-1}^\top\rVert^2
        + \lambda_T\sum_t\lVert\mathbf T_t - \mathbf T_{t-1}\rVert^2
        + \frac{(\log f - \log f_0)^2}{\sigma_f^2},
    \qquad 0 \le \mathbf e_t \le 1,

:math:`\mathbf u_{tl}` the detected landmarks, :math:`w_{tl}` the landmark's weight from its
calibration spread times a Huber weight :math:`\min(1, \delta/\lVert\mathbf r_{tl}\rVert)`
(re-weighted each round, so that a landmark the detector got wrong in one frame does not pull
the head). The identity weights are unit-variance principal components, so
:math:`\kappa_\beta\lVert\boldsymbol\beta\rVert^2` is a Gaussian prior.

**Two easy halves.** For fixed shape, each frame's pose is six numbers in a small non-linear
least squares: **Gauss–Newton** (:func:`pose_step`) with the update
:math:`R \leftarrow \exp([\boldsymbol\omega]_\times)R,\ \mathbf T \leftarrow \mathbf T +
\boldsymbol\tau`, all frames in one sparse system because the smoothness terms couple
neighbours (and the focal length, when it is estimated, couples them all). For fixed poses,
:math:`\pi` is linearised at the current shape (its Jacobian :math:`J_\pi` barely changes with
the shape), and the residual is then **linear in** :math:`(\boldsymbol\beta, \mathbf e_t)`:

.. math:: \mathbf r_{tl} \approx \mathbf b_{tl} - J_{\pi,tl}R_t\,
    [\,B_l\;\;E_l\,]\begin{bmatrix}\boldsymbol\beta\\ \mathbf e_t\end{bmatrix},

a convex quadratic with box constraints (:func:`shape_step`): the identity by its normal
equations, the expressions of all frames by coordinate descent on the box
(:func:`box_qp_sequence`), the two in turn. :func:`fit_sequence` alternates the halves.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from nerf_edu.avatar.ict import ICTModel

__all__ = ["FitConfig", "FitResult", "LandmarkModel", "box_qp_sequence", "fit_sequence",
           "projection_jacobian", "skew",
           "gauss_newton_step", "initial_poses", "objective", "project", "shape_step",
           "so3_exp", "so3_log"]


# --------------------------------------------------------------------------------------------
# Rotations and the camera
# --------------------------------------------------------------------------------------------


def skew(v: np.ndarray) -> np.ndarray:
    """(..., 3, 3) cross-product matrices :math:`[\\mathbf v]_\\times` of (..., 3) vectors."""
    z = np.zeros(v.shape[:-1])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return np.stack([np.stack([z, -w, y], -1), np.stack([w, z, -x], -1),
                     np.stack([-y, x, z], -1)], -2)


def so3_exp(w: np.ndarray) -> np.ndarray:
    r"""Rodrigues: :math:`\exp([\boldsymbol\omega]_\times)` (..., 3, 3) of axis-angle vectors
    (..., 3), radians.

    >>> np.round(so3_exp(np.array([0.0, 0.0, np.pi / 2])) @ [1.0, 0.0, 0.0], 12)
    array([0., 1., 0.])
    """
    w = np.asarray(w, dtype=np.float64)
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    K = skew(w)
    small = theta < 1e-8
    a = np.where(small, 1.0, np.sin(theta) / np.where(small, 1.0, theta))
    b = np.where(small, 0.5, (1 - np.cos(theta)) / np.where(small, 1.0, theta**2))
    return np.eye(3) + a * K + b * (K @ K)


def so3_log(R: np.ndarray) -> np.ndarray:
    """The axis-angle vectors (..., 3) of rotations (..., 3, 3) (angles in [0, π])."""
    R = np.asarray(R, dtype=np.float64)
    v = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                  R[..., 1, 0] - R[..., 0, 1]], -1)  # 2 sin θ · axis
    s = np.linalg.norm(v, axis=-1) / 2
    theta = np.arctan2(s, (np.trace(R, axis1=-2, axis2=-1) - 1) / 2)  # accurate near 0 and π
    scale = np.where(s > 1e-7, theta / (2 * np.where(s > 1e-7, s, 1.0)), 0.5)
    w = v * scale[..., None]
    near_pi = (theta > np.pi / 2) & (s <= 1e-7)  # sin θ → 0 at a half turn: the axis is
    if np.any(near_pi):                            # the column of (R + I)/2 of largest norm
        B = (R[near_pi] + np.eye(3)) / 2
        i = np.argmax(np.diagonal(B, axis1=-2, axis2=-1), axis=-1)
        axis = B[np.arange(len(B)), :, i] / np.sqrt(np.maximum(
            B[np.arange(len(B)), i, i], 1e-300))[:, None]
        flip = np.einsum("ni,ni->n", axis, v[near_pi]) < 0
        axis[flip] *= -1
        w[near_pi] = axis * theta[near_pi, None]
    return w


def project(X: np.ndarray, focal: float, centre: np.ndarray) -> np.ndarray:
    r""":math:`\pi(\mathbf X) = f(X/Z, Y/Z) + \mathbf c` (..., 2) of camera points (..., 3)
    (OpenCV axes)."""
    return focal * X[..., :2] / X[..., 2:3] + centre


def projection_jacobian(X: np.ndarray, focal: float) -> np.ndarray:
    """(..., 2, 3): the derivative of :func:`project` at ``X``."""
    inv = 1.0 / X[..., 2]
    z = np.zeros_like(inv)
    return focal * inv[..., None, None] * np.stack(
        [np.stack([np.ones_like(inv), z, -X[..., 0] * inv], -1),
         np.stack([z, np.ones_like(inv), -X[..., 1] * inv], -1)], -2)


# --------------------------------------------------------------------------------------------
# The model at the landmarks
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LandmarkModel:
    r"""The model restricted to L landmarks: ``mean`` (L, 3) :math:`\bar{\mathbf x}_l`,
    ``identity`` (L, 3, N) :math:`B_l`, ``expression`` (L, 3, K) :math:`E_l` (metres, model
    axes: +y up, face towards +z) and ``weights`` (L,) their calibration weights."""

    mean: np.ndarray
    identity: np.ndarray
    expression: np.ndarray
    weights: np.ndarray

    @classmethod
    def from_embedding(cls, model: ICTModel, embedding, n_identities: int | None = None
                       ) -> LandmarkModel:
        """The landmarks of ``embedding`` (a
        :class:`~nerf_edu.track.correspond.LandmarkEmbedding`) on ``model``, with its first
        ``n_identities`` identity components (default all)."""
        corners = model.triangles[embedding.triangle]  # (L, 3)
        lam = embedding.barycentric

        def mix(shapes: np.ndarray) -> np.ndarray:  # (S, V, 3) -> (L, 3, S)
            return np.einsum("lk,slkc->lcs", lam, shapes[:, corners].astype(np.float64))

        ids = model.identity_deltas[: n_identities]
        return cls(np.einsum("lk,lkc->lc", lam, model.vertices[corners]), mix(ids),
                   mix(model.expression_deltas), embedding.weights())

    def __len__(self) -> int:
        return len(self.mean)

    def points(self, identity: np.ndarray, expression: np.ndarray) -> np.ndarray:
        r""":math:`\bar{\mathbf x}_l + B_l\boldsymbol\beta + E_l\mathbf e_t` (T, L, 3) for
        ``identity`` (N,) and ``expression`` (T, K)."""
        base = self.mean + self.identity @ identity
        L = len(self.mean)
        flat = self.expression.reshape(L * 3, -1)  # (3L, K)
        return base + (np.asarray(expression) @ flat.T).reshape(-1, L, 3)


# --------------------------------------------------------------------------------------------
# The objective and its two halves
# --------------------------------------------------------------------------------------------


@dataclass
class FitConfig:
    """The weights of the objective (see the module docstring), in pixels² at the fitted
    image size, and the iteration counts. ``focal``: None estimates it (prior ``focal_prior``
    px with ``focal_sigma`` in log units), a number fixes it. ``joint``: each iteration is one
    Gauss–Newton step on everything (:func:`gauss_newton_step`); False alternates the two easy
    halves instead — a step on the poses alone, then :func:`shape_step` — which is simpler
    and converges far more slowly (the pose and the shape trade off: a head turned a little
    and a face a little wider project alike)."""

    identity_prior: float = 200.0
    expression_prior: float = 2.0
    expression_smoothness: float = 20.0
    rotation_smoothness: float = 2e4
    translation_smoothness: float = 2e5
    huber_px: float = 3.0
    focal: float | None = None
    focal_prior: float | None = None
    focal_sigma: float = 0.5
    rounds: int = 4
    iterations: int = 8
    tol: float = 1e-4
    joint: bool = True
    pose_iterations: int = 4
    shape_alternations: int = 4
    qp_sweeps: int = 40


@dataclass
class FitResult:
    r"""What :func:`fit_sequence` found: ``focal`` and ``centre`` (pixels), per frame
    ``rotation`` (T, 3, 3) and ``translation`` (T, 3) (model → OpenCV camera), ``identity``
    (N,) and ``expression`` (T, K), the ``residual`` (T, L, 2) pixels (detected minus
    projected) and ``history`` (one record per round: cost, RMS and median error)."""

    focal: float
    centre: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    identity: np.ndarray
    expression: np.ndarray
    residual: np.ndarray
    history: list[dict] = field(default_factory=list)

    @property
    def error(self) -> np.ndarray:
        """(T, L) reprojection error of every landmark in every frame, pixels."""
        return np.linalg.norm(self.residual, axis=-1)


def _data_cost(x, u, w, R, T, focal, centre) -> float:
    X = np.einsum("tij,tlj->tli", R, x) + T[:, None]
    return float((w * ((u - project(X, focal, centre)) ** 2).sum(-1)).sum())


def _pose_prior_cost(R, T, focal, cfg: FitConfig, focal_prior: float | None) -> float:
    cost = 0.0
    if len(R) > 1:
        cost += cfg.rotation_smoothness * float((so3_log(R[1:] @ np.swapaxes(R[:-1], -1, -2))
                                                 ** 2).sum())
        cost += cfg.translation_smoothness * float(((T[1:] - T[:-1]) ** 2).sum())
    if focal_prior is not None:
        cost += (math.log(focal / focal_prior) / cfg.focal_sigma) ** 2
    return cost


def _shape_prior_cost(identity, e, cfg: FitConfig) -> float:
    return (cfg.identity_prior * float(identity @ identity)
            + cfg.expression_prior * float((e**2).sum())
            + cfg.expression_smoothness * float(((e[1:] - e[:-1]) ** 2).sum()))


def objective(x, u, w, R, T, focal, centre, identity, e, cfg: FitConfig,
              focal_prior: float | None) -> float:
    """The objective :math:`E` of the module docstring: ``x`` (T, L, 3) the model-space
    landmarks of ``identity`` and ``e``, ``u`` (T, L, 2) detections, ``w`` (T, L) weights,
    ``focal_prior`` None when the focal length is fixed."""
    return (_data_cost(x, u, w, R, T, focal, centre) + _shape_prior_cost(identity, e, cfg)
            + _pose_prior_cost(R, T, focal, cfg, focal_prior))


def initial_poses(x: np.ndarray, u: np.ndarray, focal: float, centre: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    r"""A first pose for every frame from a scaled-orthographic camera: the affine map
    :math:`\mathbf u \approx P\mathbf x + \mathbf p` by least squares, its 2 × 3 part
    :math:`P` replaced by the nearest :math:`s[\mathbf r_1; \mathbf r_2]` with orthonormal rows,
    :math:`\mathbf r_3 = \mathbf r_1\times\mathbf r_2`, depth :math:`Z = f/s`. ``x`` (L, 3) or
    (T, L, 3), ``u`` (T, L, 2); returns ``(R (T, 3, 3), T (T, 3))``."""
    x = np.broadcast_to(x, (u.shape[0],) + x.shape[-2:])
    xc = x - x.mean(1, keepdims=True)
    uc = u - u.mean(1, keepdims=True)
    rotations, translations = [], []
    for t in range(u.shape[0]):
        P = np.linalg.lstsq(xc[t], uc[t], rcond=None)[0].T  # (2, 3)
        U, S, Vt = np.linalg.svd(P, full_matrices=False)
        rows = U @ Vt
        s = S.mean()
        R = np.vstack([rows, np.cross(rows[0], rows[1])])
        depth = focal / s
        centre_3d = R @ x[t].mean(0)
        xy = (u[t].mean(0) - centre) * depth / focal
        T = np.array([xy[0], xy[1], depth]) - centre_3d
        rotations.append(R)
        translations.append(T)
    return np.stack(rotations), np.stack(translations)


def gauss_newton_step(model: LandmarkModel, u, w, state: dict, cfg: FitConfig, *,
                      shape: bool = True, estimate_focal: bool, focal_prior: float | None,
                      damping: float = 1e-4, chunk: int = 64, extra=None
                      ) -> tuple[dict, bool, float]:
    r"""One Gauss–Newton (Levenberg–Marquardt) step on everything at once: every frame's pose
    :math:`(\boldsymbol\omega_t, \boldsymbol\tau_t)` and expression :math:`\mathbf e_t`, the
    identity :math:`\boldsymbol\beta` and, when ``estimate_focal``, :math:`\log f`
    (``shape=False``: the poses and the focal length only, the shape held).

    The Jacobian of landmark :math:`l`'s projection in frame :math:`t` has a part per
    unknown: :math:`J_\pi[-[R\mathbf x]_\times\;\; I]` for the pose (the update
    :math:`R \leftarrow e^{[\boldsymbol\omega]_\times}R` moves :math:`\mathbf X` by
    :math:`-[R\mathbf x]_\times\boldsymbol\omega`), :math:`J_\pi R E_l` for the expression,
    :math:`J_\pi R B_l` for the identity, :math:`\pi - \mathbf c` for :math:`\log f`. Ordered
    frame by frame, the normal equations are block-tridiagonal (the smoothness terms couple
    neighbours) with a dense border (the identity and the focal length couple all frames): the
    frame unknowns are eliminated by a banded Cholesky solve (:func:`_band_solve`), the
    border's Schur complement is solved densely. Expressions at a bound whose gradient points
    out of :math:`[0, 1]` are held there (an active set); the others move and are clipped.

    ``state``: ``R`` (T, 3, 3), ``T`` (T, 3), ``focal``, ``identity`` (N,), ``expression``
    (T, K). ``extra``: another term of the objective on each frame's own unknowns — an object
    with ``normal(state, shape) -> (H (T, m, m), g (T, m))`` (its Gauss–Newton normal
    equations on the pose, and the expression when ``shape``; ``g`` the descent side) and
    ``cost(state) -> float`` (:mod:`nerf_edu.track.refine`'s photometric term).
    Returns ``(state, accepted, cost)``: the step is kept only if it
    lowers the objective (else the damping grows, up to six times)."""
    R, T, focal = state["R"], state["T"], state["focal"]
    beta, e = state["identity"], state["expression"]
    n, K = e.shape
    N = len(beta)
    m = 6 + (K if shape else 0)  # unknowns of one frame
    nz = (N if shape else 0) + (1 if estimate_focal else 0)  # unknowns shared by all frames
    H_yy = np.zeros((n, m, m))
    H_yz = np.zeros((n, m, nz))
    H_zz = np.zeros((nz, nz))
    g_y = np.zeros((n, m))
    g_z = np.zeros(nz)
    for s in range(0, n, chunk):
        sl = slice(s, min(s + chunk, n))
        t = sl.stop - sl.start
        x = model.points(beta, e[sl])
        Rx = np.einsum("tij,tlj->tli", R[sl], x)
        X = Rx + T[sl, None]
        pred = project(X, focal, centre := state["centre"])
        r = (u[sl] - pred).reshape(t, -1)
        Jp = projection_jacobian(X, focal)  # (t, L, 2, 3)
        parts = [Jp @ -skew(Rx), Jp]
        border = []
        if shape:
            JpR = Jp @ R[sl, None]
            parts.append(JpR @ model.expression)
            border.append(JpR @ model.identity)
        if estimate_focal:
            border.append((pred - centre)[..., None])
        Jy = np.concatenate(parts, -1).reshape(t, -1, m)
        ws = np.repeat(w[sl], 2, axis=1)[..., None]
        WJy = ws * Jy
        H_yy[sl] = np.swapaxes(WJy, 1, 2) @ Jy
        g_y[sl] = (np.swapaxes(WJy, 1, 2) @ r[..., None])[..., 0]
        if nz:
            Jz = np.concatenate(border, -1).reshape(t, -1, nz)
            H_yz[sl] = np.swapaxes(WJy, 1, 2) @ Jz
            WJz = (ws * Jz).reshape(-1, nz)
            H_zz += WJz.T @ Jz.reshape(-1, nz)
            g_z += WJz.T @ r.reshape(-1)
    # priors and smoothness (their Gauss–Newton terms are exact: they are quadratic)
    lam = np.array([cfg.rotation_smoothness] * 3 + [cfg.translation_smoothness] * 3
                   + ([cfg.expression_smoothness] * K if shape else []))
    if n > 1:
        diff = np.concatenate([so3_log(R[1:] @ np.swapaxes(R[:-1], -1, -2)), T[1:] - T[:-1]]
                              + ([e[1:] - e[:-1]] if shape else []), 1)  # (T-1, m)
        ends = np.full(n, 2.0)
        ends[[0, -1]] = 1.0
        H_yy[:, np.arange(m), np.arange(m)] += ends[:, None] * lam
        g_y[1:] -= lam * diff
        g_y[:-1] += lam * diff
    if shape:
        H_yy[:, np.arange(6, m), np.arange(6, m)] += cfg.expression_prior
        g_y[:, 6:] -= cfg.expression_prior * e
        H_zz[np.arange(N), np.arange(N)] += cfg.identity_prior
        g_z[:N] -= cfg.identity_prior * beta
    if estimate_focal:
        H_zz[-1, -1] += 1 / cfg.focal_sigma**2
        if focal_prior is not None:
            g_z[-1] -= math.log(focal / focal_prior) / cfg.focal_sigma**2
    if extra is not None:  # another term on each frame's pose and expression (photometric)
        H_extra, g_extra = extra.normal(state, shape)
        H_yy += H_extra
        g_y += g_extra
    # active set: expressions at a bound that the step would push out of it stay there
    fixed = np.zeros((n, m), dtype=bool)
    if shape:
        fixed[:, 6:] = ((e <= 0.0) & (g_y[:, 6:] < 0)) | ((e >= 1.0) & (g_y[:, 6:] > 0))
    prior = focal_prior if estimate_focal else None

    def total(st: dict) -> float:
        return _cost(model, u, w, st, cfg, prior) + (extra.cost(st) if extra is not None else 0)

    before = total(state)
    coupling = lam if n > 1 else np.zeros(m)
    for _ in range(6):
        A = H_yy + damping * np.einsum("tii->ti", H_yy)[..., None] * np.eye(m)
        A[fixed] = 0.0
        A.transpose(0, 2, 1)[fixed] = 0.0
        A[:, np.arange(m), np.arange(m)] += fixed  # a held unknown: the equation δ = 0
        keep = (~fixed).astype(float)
        couple = coupling[None] * keep[1:] * keep[:-1] if n > 1 else None
        by = (g_y * keep).reshape(-1, 1)
        Byz = (H_yz * keep[..., None]).reshape(n * m, nz)
        sol = _band_solve(A, couple, np.concatenate([by, Byz], 1))
        if nz:
            S = H_zz + damping * np.diag(np.diag(H_zz)) - Byz.T @ sol[:, 1:]
            dz = np.linalg.solve(S, g_z - Byz.T @ sol[:, 0])
            dy = sol[:, 0] - sol[:, 1:] @ dz
        else:
            dz, dy = np.zeros(0), sol[:, 0]
        dy = dy.reshape(n, m)
        new = dict(state)
        new["R"] = so3_exp(dy[:, :3]) @ R
        new["T"] = T + dy[:, 3:6]
        if shape:
            new["expression"] = np.clip(e + dy[:, 6:], 0.0, 1.0)
            new["identity"] = beta + dz[:N]
        if estimate_focal:
            new["focal"] = focal * math.exp(float(np.clip(dz[-1], -0.5, 0.5)))
        if _in_front(model, new):
            after = total(new)
            if after <= before:
                return new, True, after
        damping = max(damping * 10, 1e-6)
    return state, False, before


def _band_solve(blocks: np.ndarray, coupling: np.ndarray | None, rhs: np.ndarray
                ) -> np.ndarray:
    r"""Solve :math:`A\mathbf y = \mathbf b` for a symmetric positive-definite
    block-tridiagonal :math:`A` — dense diagonal blocks ``blocks`` (T, m, m), and between
    frames :math:`t` and :math:`t+1` the diagonal block :math:`-\mathrm{diag}(c_t)`,
    ``coupling`` (T-1, m) — by a banded Cholesky factorisation (lower bandwidth :math:`m`:
    :math:`O(Tm^3)` work, not :math:`O(T^3m^3)`). ``rhs`` (T·m, c)."""
    from scipy.linalg import cho_solve_banded, cholesky_banded

    n, m, _ = blocks.shape
    ab = np.zeros((m + 1, n * m))
    a, b = np.tril_indices(m)
    ab[np.tile(a - b, n), (m * np.arange(n)[:, None] + b).ravel()] = blocks[:, a, b].ravel()
    if n > 1 and coupling is not None:
        ab[m, : (n - 1) * m] = -np.asarray(coupling).reshape(-1)
    factor = cholesky_banded(ab, lower=True, check_finite=False)
    return cho_solve_banded((factor, True), rhs, check_finite=False)


def _in_front(model: LandmarkModel, state: dict) -> bool:
    x = model.points(state["identity"], state["expression"])
    z = np.einsum("tj,tlj->tl", state["R"][:, 2], x) + state["T"][:, None, 2]
    return bool(np.all(z > 0))


def _cost(model: LandmarkModel, u, w, state: dict, cfg: FitConfig, focal_prior) -> float:
    x = model.points(state["identity"], state["expression"])
    return objective(x, u, w, state["R"], state["T"], state["focal"], state["centre"],
                     state["identity"], state["expression"], cfg, focal_prior)


def box_qp_sequence(H: np.ndarray, g: np.ndarray, smoothness: float, x0: np.ndarray, *,
                    sweeps: int = 40, lo: float = 0.0, hi: float = 1.0,
                    tol: float = 1e-5) -> np.ndarray:
    r"""Minimise :math:`\sum_t \tfrac12\mathbf x_t^\top H_t\mathbf x_t - \mathbf g_t^\top
    \mathbf x_t + \tfrac{\lambda}{2}\sum_t\lVert\mathbf x_t - \mathbf x_{t-1}\rVert^2` over
    :math:`lo \le \mathbf x_t \le hi` by exact coordinate descent (each coordinate, in turn,
    set to the clipped minimiser of the objective along it — the frames of even and odd index
    alternately, so that a frame's neighbours are never changing while it is). Convex, so it
    converges to the minimum. ``H`` (T, K, K) positive semi-definite, ``g`` (T, K), ``x0``
    (T, K) the start; at most ``sweeps`` sweeps, fewer once one changes no coordinate by more
    than ``tol``.

    >>> H = np.array([[[2.0, 0.0], [0.0, 2.0]]]); g = np.array([[1.0, 4.0]])
    >>> box_qp_sequence(H, g, 0.0, np.zeros((1, 2))).round(6).tolist()   # 0.5, and 2 → 1
    [[0.5, 1.0]]
    """
    x = np.clip(np.array(x0, dtype=np.float64), lo, hi)
    n, k = x.shape
    Hx = np.einsum("tij,tj->ti", H, x)
    diag = np.einsum("tii->ti", H)
    # per colour (even, odd frames): the frames, their neighbours (padded with a zero row),
    # and the denominator of every coordinate's update
    xp = np.zeros((n + 1, k))  # row n stays zero: the missing neighbour of an end frame
    parts = []
    for frames in (np.arange(0, n, 2), np.arange(1, n, 2)):
        left = np.where(frames > 0, frames - 1, n)
        right = np.where(frames < n - 1, frames + 1, n)
        count = (frames > 0).astype(float) + (frames < n - 1)
        den = np.maximum(diag[frames] + smoothness * count[:, None], 1e-12)
        parts.append((frames, left, right, den))
    xp[:n] = x
    for _ in range(sweeps):
        start = xp[:n].copy()
        for j in range(k):
            for frames, left, right, den in parts:
                if not len(frames):
                    continue
                old = xp[frames, j]
                num = g[frames, j] - Hx[frames, j] + diag[frames, j] * old \
                    + smoothness * (xp[left, j] + xp[right, j])
                new = np.minimum(np.maximum(num / den[:, j], lo), hi)
                xp[frames, j] = new
                Hx[frames] += H[frames, :, j] * (new - old)[:, None]
        if np.abs(xp[:n] - start).max() <= tol:
            break
    return xp[:n]


def shape_step(model: LandmarkModel, u, w, R, T, focal, centre, identity, expression,
               cfg: FitConfig, *, chunk: int = 64) -> tuple[np.ndarray, np.ndarray]:
    r"""One Gauss–Newton step on the shape for fixed poses and focal length: the residual
    linearised in :math:`(\boldsymbol\beta, \mathbf e_t)` (module docstring), its normal
    equations accumulated ``chunk`` frames at a time (:math:`H_{\beta\beta}`, and per frame
    :math:`H_{\beta e}`, :math:`H_{ee}`), then the identity (normal equations with its prior)
    and the expressions (:func:`box_qp_sequence` with their prior and smoothness) in turn.
    Returns ``(identity, expression)``."""
    n, K = expression.shape
    N = model.identity.shape[-1]
    H_bb = np.zeros((N, N))
    g_b = np.zeros(N)
    H_be = np.zeros((n, N, K))
    H_ee = np.zeros((n, K, K))
    g_e = np.zeros((n, K))
    for s in range(0, n, chunk):
        sl = slice(s, min(s + chunk, n))
        x = model.points(identity, expression[sl])
        X = np.einsum("tij,tlj->tli", R[sl], x) + T[sl, None]
        Jp = projection_jacobian(X, focal) @ R[sl, None]  # (t, L, 2, 3): J_π R
        A_b = (Jp @ model.identity).reshape(len(Jp), -1, N)  # (t, 2L, N)
        A_e = (Jp @ model.expression).reshape(len(Jp), -1, K)  # (t, 2L, K)
        r = (u[sl] - project(X, focal, centre)).reshape(len(Jp), -1)
        b = r + A_b @ identity + np.einsum("tak,tk->ta", A_e, expression[sl])
        ws = np.repeat(w[sl], 2, axis=1)[..., None]  # (t, 2L, 1): one weight per landmark
        Wb, We = ws * A_b, ws * A_e
        H_bb += Wb.reshape(-1, N).T @ A_b.reshape(-1, N)
        g_b += Wb.reshape(-1, N).T @ b.reshape(-1)
        H_be[sl] = np.swapaxes(Wb, 1, 2) @ A_e
        H_ee[sl] = np.swapaxes(We, 1, 2) @ A_e
        g_e[sl] = np.einsum("tak,ta->tk", We, b)
    # objective halved: ½xᵀHx − gᵀx with H = AᵀWA + κ I + smoothness (λ counted per pair)
    H_ee += cfg.expression_prior * np.eye(K)
    beta, e = identity.copy(), expression.copy()
    for _ in range(cfg.shape_alternations):
        rhs = g_b - np.einsum("tnk,tk->n", H_be, e)
        beta = np.linalg.solve(H_bb + cfg.identity_prior * np.eye(N), rhs)
        e = box_qp_sequence(H_ee, g_e - np.einsum("tnk,n->tk", H_be, beta),
                            cfg.expression_smoothness, e, sweeps=cfg.qp_sweeps)
    return beta, e


# --------------------------------------------------------------------------------------------
# The whole fit
# --------------------------------------------------------------------------------------------


def fit_sequence(model: LandmarkModel, points: np.ndarray, centre, cfg: FitConfig | None = None,
                 *, progress=None, log=None) -> FitResult:
    r"""Fit ``model`` to the landmarks ``points`` (T, L, 2) (pixels, x right, y down) of a
    sequence seen by a camera with principal point ``centre`` (2,).

    1. Poses for the mean shape: :func:`initial_poses`, then ``cfg.pose_iterations``
       Gauss–Newton steps on the poses alone.
    2. The shape for those poses: :func:`shape_step` (linear least squares).
    3. ``cfg.rounds`` rounds of at most ``cfg.iterations`` joint Gauss–Newton steps
       (:func:`gauss_newton_step`; a round ends early when a step gains less than ``cfg.tol``
       of the cost), each followed by new Huber weights. With ``cfg.joint`` False, each
       iteration is instead a step on the poses, then :func:`shape_step`.

    The focal length is ``cfg.focal``, or estimated from ``cfg.focal_prior`` (default: a
    50° field of view across twice the principal point's x). ``progress`` wraps the rounds;
    ``log`` receives each round's record."""
    cfg = cfg or FitConfig()
    u = np.asarray(points, dtype=np.float64)
    centre = np.asarray(centre, dtype=np.float64)
    n = len(u)
    K = model.expression.shape[-1]
    N = model.identity.shape[-1]
    estimate = cfg.focal is None
    prior = (cfg.focal_prior or centre[0] / math.tan(math.radians(25.0))) if estimate else None
    focal = prior if estimate else float(cfg.focal)
    base_w = np.broadcast_to(model.weights, u.shape[:2])
    w = base_w.copy()
    identity, expression = np.zeros(N), np.zeros((n, K))
    R, T = initial_poses(model.points(identity, expression[:1])[0], u, focal, centre)
    state = {"R": R, "T": T, "focal": focal, "identity": identity, "expression": expression,
             "centre": centre}
    for _ in range(cfg.pose_iterations):
        state, ok, _ = gauss_newton_step(model, u, w, state, cfg, shape=False,
                                         estimate_focal=estimate, focal_prior=prior)
    state["identity"], state["expression"] = shape_step(
        model, u, w, state["R"], state["T"], state["focal"], centre, identity, expression, cfg)
    history = []
    rounds = range(cfg.rounds) if progress is None else progress(range(cfg.rounds))
    steps = 0
    for k in rounds:
        cost = _cost(model, u, w, state, cfg, prior)
        for _ in range(cfg.iterations):
            if cfg.joint:
                state, ok, new_cost = gauss_newton_step(model, u, w, state, cfg,
                                                        estimate_focal=estimate,
                                                        focal_prior=prior)
            else:  # the halves in turn: poses (and focal length), then the shape
                state, ok, _ = gauss_newton_step(model, u, w, state, cfg, shape=False,
                                                 estimate_focal=estimate, focal_prior=prior)
                state["identity"], state["expression"] = shape_step(
                    model, u, w, state["R"], state["T"], state["focal"], centre,
                    state["identity"], state["expression"], cfg)
                new_cost, ok = _cost(model, u, w, state, cfg, prior), True
            steps += 1
            gain = cost - new_cost
            cost = new_cost
            if not ok or gain < cfg.tol * cost:
                break
        x = model.points(state["identity"], state["expression"])
        X = np.einsum("tij,tlj->tli", state["R"], x) + state["T"][:, None]
        err = np.linalg.norm(u - project(X, state["focal"], centre), axis=-1)
        w = base_w * np.minimum(1.0, cfg.huber_px / np.maximum(err, 1e-9))
        rec = {"round": k + 1, "steps": steps, "focal": float(state["focal"]),
               "cost": float(cost), "rms_px": float(np.sqrt((err**2).mean())),
               "median_px": float(np.median(err))}
        history.append(rec)
        if log is not None:
            log(rec)
    x = model.points(state["identity"], state["expression"])
    X = np.einsum("tij,tlj->tli", state["R"], x) + state["T"][:, None]
    return FitResult(float(state["focal"]), centre, state["R"], state["T"], state["identity"],
                     state["expression"], u - project(X, state["focal"], centre), history)
