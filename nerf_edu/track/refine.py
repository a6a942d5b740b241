r"""Photometric refinement of the tracked poses: every frame must see the same skin.

The landmark fit (:mod:`nerf_edu.track.fit`) places the face to within a pixel or two of the
detector's landmarks, but the detector is itself off by about two pixels, differently in each
frame and for each pose (measured on a video rendered with known meshes: 1.8 px median at
256² against the true mesh), and the fit follows it: the head's rotation comes out a few
degrees off, its depth a centimetre, varying from frame to frame. An avatar trained on such
meshes sees the same point of the head land in different places of its canonical space and
blurs it. The image itself is far more precise than the landmarks: skin pores, the hairline,
the eyebrows' edges. Two frames of a head agree in colour where the mesh puts the same
surface point — so we ask them to.

**The term.** Take surface points :math:`\mathbf x_{tv}` of the tracked mesh (model space:
the identity, plus frame :math:`t`'s expression), project them, and compare the colour each
frame sees there with one colour per point :math:`\mathbf c_v` (the points' texture) times a
colour gain :math:`\mathbf g_t` per frame (exposure, white balance):

.. math::

    E_\text{photo} = \frac{1}{\sigma_c^2}\sum_t\sum_{v\,\text{visible}} \omega_{tv}\,
        \bigl\lVert I_t\bigl(\pi(R_t\mathbf x_{tv} + \mathbf T_t)\bigr) - \mathbf g_t\odot
        \mathbf c_v\bigr\rVert^2 .

A point is visible in a frame when its normal faces the camera and it lies inside the matte;
:math:`\omega_{tv}` are Huber weights (hair that moves, a shadow, teeth behind parted lips).
For fixed poses, the texture and the gains are weighted means (:meth:`PhotometricTerm.update`);
for a fixed texture, each pose is a Gauss–Newton step with the Jacobian
:math:`\nabla I_t\; J_\pi\, [-[R\mathbf x]_\times\;\; I]` — the image gradient times the
landmark fit's own pose Jacobian — added to the landmark term, which keeps the head where the
landmarks say on average (:func:`~nerf_edu.track.fit.gauss_newton_step` with ``extra``).

The photometric term is precise but short-sighted: it sees a misalignment only within the
image's blur. So it runs coarse to fine: on the images blurred by :math:`\sigma` = 4, 2 and
1 px in turn, at most 256 px per side.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nerf_edu.track.fit import (
    FitConfig,
    LandmarkModel,
    gauss_newton_step,
    project,
    projection_jacobian,
    skew,
)

__all__ = ["PhotometricTerm", "RefineConfig", "refine_poses", "surface_model", "surface_points"]


@dataclass
class RefineConfig:
    """``levels``: the blur of each pass (px); ``rounds``: texture updates per pass;
    ``steps``: Gauss–Newton steps per round; ``sigma``: the colour noise :math:`\\sigma_c`
    (its weight against the landmarks' pixels²: ``(landmark_px / sigma)²``); ``huber``: the
    Huber threshold in colour units; ``max_size``: the largest image side it works on;
    ``highpass_px``: the images minus their blur by this many pixels (a band-pass: the
    shading, which changes as the head turns in the room's light, is left out; None keeps
    the colours)."""

    levels: tuple[float, ...] = (4.0, 2.0, 1.0)
    rounds: int = 2
    steps: int = 3
    sigma: float = 0.04
    landmark_px: float = 2.0
    huber: float = 0.08
    max_size: int = 256
    highpass_px: float | None = 8.0


def surface_points(vertices: np.ndarray, triangles: np.ndarray, keep: np.ndarray,
                   n: int = 4000, seed: int = 0) -> np.ndarray:
    """``n`` vertex ids (at most) of the mesh spread evenly over its area among the vertices
    where ``keep`` (V,) is true: each vertex drawn with probability proportional to the area
    it stands for (a third of each triangle around it)."""
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    weight = np.zeros(len(vertices))
    for k in range(3):
        np.add.at(weight, triangles[:, k], area / 3)
    weight = np.where(keep, weight, 0.0)
    candidates = np.flatnonzero(weight > 0)
    if len(candidates) <= n:
        return candidates
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(candidates, size=n, replace=False,
                              p=weight[candidates] / weight[candidates].sum()))


def surface_model(model, vertex_ids: np.ndarray) -> LandmarkModel:
    """The model's vertices ``vertex_ids`` (ids among the model's own vertices) as a
    :class:`~nerf_edu.track.fit.LandmarkModel`: each a "landmark" at a corner of a triangle
    that holds it (barycentric coordinates (1, 0, 0) up to order), weight 1."""
    from nerf_edu.track.correspond import LandmarkEmbedding

    vertex_ids = np.asarray(vertex_ids, dtype=np.int64)
    flat = model.triangles.reshape(-1)
    first = np.full(len(model.vertices), -1, dtype=np.int64)
    first[flat[::-1]] = np.arange(len(flat))[::-1]  # the first corner slot holding each vertex
    slot = first[vertex_ids]
    if np.any(slot < 0):
        raise ValueError("surface_model: a vertex id is on no triangle")
    bary = np.zeros((len(vertex_ids), 3))
    bary[np.arange(len(vertex_ids)), slot % 3] = 1.0
    n = len(vertex_ids)
    emb = LandmarkEmbedding(slot // 3, bary, np.zeros(n), np.ones(n), 1)
    return LandmarkModel.from_embedding(model, emb)


def _bilinear(images: np.ndarray, uv: np.ndarray):
    """Colours (T, P, C) and their gradients (T, P, C, 2) (per pixel, d/du and d/dv) of
    ``images`` (T, H, W, C) at pixel coordinates ``uv`` (T, P, 2) (pixel centres at +0.5),
    by bilinear interpolation of the four neighbouring pixels (clamped at the border)."""
    t, h, w = images.shape[:3]
    x = np.clip(uv[..., 0] - 0.5, 0, w - 1.001)
    y = np.clip(uv[..., 1] - 0.5, 0, h - 1.001)
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]
    frame = np.arange(t)[:, None]
    i00 = images[frame, y0, x0]
    i01 = images[frame, y0, x0 + 1]
    i10 = images[frame, y0 + 1, x0]
    i11 = images[frame, y0 + 1, x0 + 1]
    colour = (1 - fy) * ((1 - fx) * i00 + fx * i01) + fy * ((1 - fx) * i10 + fx * i11)
    du = (1 - fy) * (i01 - i00) + fy * (i11 - i10)
    dv = (1 - fx) * (i10 - i00) + fx * (i11 - i01)
    return colour, np.stack([du, dv], -1)


class PhotometricTerm:
    r""":math:`E_\text{photo}` of the module docstring for surface points of the model —
    ``surface``, a :class:`~nerf_edu.track.fit.LandmarkModel` of them (their place in the mean
    shape and how the identity and the expressions move them) with unit normals ``normals``
    (P, 3) — in ``images`` (T, H, W, 3) float32 in [0, 1] with ``mattes`` (T, H, W), seen by a
    camera of focal length ``focal`` and principal point ``centre`` (pixels of these images,
    the same as the state's); ``weight`` multiplies it (pixels² per unit of colour²)."""

    def __init__(self, images, mattes, surface: LandmarkModel, normals, focal, centre, *,
                 weight: float, huber: float, chunk: int = 16) -> None:
        self.images, self.mattes = images, mattes
        self.surface, self.normals = surface, normals
        self.focal, self.centre = float(focal), np.asarray(centre, dtype=np.float64)
        self.weight, self.huber, self.chunk = float(weight), float(huber), int(chunk)
        n, p = len(images), len(surface)
        self.texture = np.zeros((p, 3))
        self.gain = np.ones((n, 3))
        self.omega = np.zeros((n, p))  # visibility × Huber weight, fixed between updates

    def _camera(self, state: dict, sl: slice):
        """``(R x, R x + T)`` (t, P, 3) of the frames ``sl``: the points in the camera."""
        x = self.surface.points(state["identity"], state["expression"][sl])
        Rx = np.einsum("tij,tpj->tpi", state["R"][sl], x)
        return Rx, Rx + state["T"][sl, None]

    def update(self, state: dict) -> dict:
        """New visibility, texture, gains and Huber weights for the poses of ``state``;
        returns their statistics."""
        n, p = len(self.images), len(self.surface)
        colours = np.zeros((n, p, 3))
        visible = np.zeros((n, p), dtype=bool)
        h, w = self.images.shape[1:3]
        for start in range(0, n, self.chunk):
            sl = slice(start, min(start + self.chunk, n))
            _, X = self._camera(state, sl)
            uv = project(X, self.focal, self.centre)
            normal = np.einsum("tij,pj->tpi", state["R"][sl], self.normals)
            facing = (normal * X).sum(-1) < -0.3 * np.linalg.norm(X, axis=-1)
            inside = (uv[..., 0] > 1) & (uv[..., 0] < w - 1) & (uv[..., 1] > 1) & \
                (uv[..., 1] < h - 1)
            alpha, _ = _bilinear(self.mattes[sl, ..., None], uv)
            visible[sl] = facing & inside & (alpha[..., 0] > 0.9)
            colours[sl] = _bilinear(self.images[sl], uv)[0]
        omega = visible.astype(np.float64)
        for _ in range(3):  # texture and gains as weighted means, then Huber weights
            wsum = np.maximum(omega.sum(0), 1e-9)[:, None]
            self.texture = (omega[..., None] * colours / self.gain[:, None]).sum(0) / wsum
            tex = self.texture[None] * omega[..., None]
            self.gain = ((colours * tex).sum(1) / np.maximum((tex * self.texture[None]).sum(1),
                                                             1e-9))
            self.gain /= np.maximum(np.median(self.gain, axis=0, keepdims=True), 1e-9)
            r = np.linalg.norm(colours - self.gain[:, None] * self.texture[None], axis=-1)
            omega = visible * np.minimum(1.0, self.huber / np.maximum(r, 1e-9))
        self.omega = omega
        return {"visible": float(visible.mean()), "residual": float(np.median(r[visible]))}

    def normal(self, state: dict, shape: bool = False):
        """``(H (T, m, m), g (T, m))``: this term's Gauss–Newton normal equations on each
        frame's pose (m = 6) and, when ``shape``, its expression too (m = 6 + K); ``g`` the
        descent side, the weight applied."""
        n = len(self.images)
        K = self.surface.expression.shape[-1]
        m = 6 + (K if shape else 0)
        H = np.zeros((n, m, m))
        g = np.zeros((n, m))
        for start in range(0, n, self.chunk):
            sl = slice(start, min(start + self.chunk, n))
            Rx, X = self._camera(state, sl)
            uv = project(X, self.focal, self.centre)
            colour, grad = _bilinear(self.images[sl], uv)  # (t, P, 3), (t, P, 3, 2)
            r = colour - self.gain[sl, None] * self.texture[None]
            # d colour_c / d unknowns = ∇I_c · J, J = J_π [−[Rx]×, I, R E] (2 × m) per point;
            # the three channels enter through G = Σ_c ω ∇I_c ∇I_cᵀ (2 × 2) and
            # b = Σ_c ω ∇I_c r_c: Hessian Σ_p Jᵀ G J, gradient Σ_p Jᵀ b
            Jp = projection_jacobian(X, self.focal)  # (t, P, 2, 3)
            parts = [Jp @ -skew(Rx), Jp]
            if shape:  # (J_π R) E, summed over the 3 coordinates by hand (faster than einsum)
                JR = Jp @ state["R"][sl, None]
                E = self.surface.expression
                parts.append(sum(JR[..., i, None] * E[None, :, None, i, :] for i in range(3)))
            J = np.concatenate(parts, -1)  # (t, P, 2, m)
            om = self.omega[sl][..., None] * self.weight  # (t, P, 1)
            G = sum(grad[:, :, c, :, None] * (om[..., None] * grad[:, :, c, None, :])
                    for c in range(3))  # (t, P, 2, 2)
            b = (grad * (om * r)[..., None]).sum(2)  # (t, P, 2)
            t = len(r)
            GJ = (G @ J).reshape(t, -1, m)
            Jf = J.reshape(t, -1, m)
            H[sl] = np.swapaxes(Jf, 1, 2) @ GJ
            # the residual falls along −J: the descent side is −Jᵀ b
            g[sl] = -(np.swapaxes(Jf, 1, 2) @ b.reshape(t, -1, 1))[..., 0]
        return H, g

    def cost(self, state: dict) -> float:
        n = len(self.images)
        total = 0.0
        for start in range(0, n, self.chunk):
            sl = slice(start, min(start + self.chunk, n))
            _, X = self._camera(state, sl)
            colour, _ = _bilinear(self.images[sl], project(X, self.focal, self.centre))
            r = colour - self.gain[sl, None] * self.texture[None]
            total += float((self.omega[sl, :, None] * r**2).sum())
        return self.weight * total


def _band(image: np.ndarray, sigma: float, highpass: float | None) -> np.ndarray:
    """``image`` blurred by ``sigma`` px, minus (when ``highpass``) its blur by ``highpass``
    px, plus one half: detail on a grey ground."""
    import cv2

    low = cv2.GaussianBlur(image, (0, 0), sigma)
    if highpass is None:
        return low
    return low - cv2.GaussianBlur(image, (0, 0), max(highpass, 2 * sigma)) + 0.5


def refine_poses(images: np.ndarray, mattes: np.ndarray, model: LandmarkModel,
                 landmarks: np.ndarray, weights: np.ndarray, state: dict,
                 surface: LandmarkModel, normals: np.ndarray, fit: FitConfig,
                 cfg: RefineConfig | None = None, *, expressions: bool = True,
                 progress=None, log=None) -> tuple[dict, list[dict]]:
    """Refine the poses (and, with ``expressions``, the expressions) of ``state`` — the
    landmark fit's, at the images' pixel scale — by the photometric term of the surface points
    ``surface`` / ``normals`` in ``images`` (T, H, W, 3) and ``mattes`` (T, H, W), coarse to
    fine, the landmark term of ``model`` at ``landmarks`` (T, L, 2) with ``weights`` (T, L)
    holding it in place. Returns the new state and one record per round (blur, texture
    residual, share of points visible, cost)."""

    cfg = cfg or RefineConfig()
    weight = (cfg.landmark_px / cfg.sigma) ** 2
    history = []
    passes = [(sigma, k) for sigma in cfg.levels for k in range(cfg.rounds)]
    loop = passes if progress is None else progress(passes)
    blurred: dict[float, np.ndarray] = {}
    for sigma, k in loop:
        if sigma not in blurred:
            blurred.clear()
            blurred[sigma] = np.stack([_band(im, sigma, cfg.highpass_px) for im in images])
        term = PhotometricTerm(blurred[sigma], mattes, surface, normals, state["focal"],
                               state["centre"], weight=weight, huber=cfg.huber)
        stats = term.update(state)
        cost = term.cost(state)
        for _ in range(cfg.steps):
            state, ok, cost = gauss_newton_step(model, landmarks, weights, state, fit,
                                                shape=expressions, estimate_focal=False,
                                                focal_prior=None, extra=term)
            if not ok:
                break
        rec = {"blur_px": sigma, "round": k + 1, **stats, "cost": float(cost)}
        history.append(rec)
        if log is not None:
            log(rec)
    return state, history
