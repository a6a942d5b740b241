r"""Where on the head model each of mediapipe's 478 landmarks lies: found by rendering the model.

A detector's landmarks are defined by its training data, not by any mesh: mediapipe's point 61
is "the right mouth corner" as its annotators saw it. To fit the ICT model to them, each
landmark :math:`l` needs a fixed place on the model's surface, a triangle :math:`t_l` and
barycentric coordinates :math:`\boldsymbol\lambda_l`, so that in any shape of the model

.. math:: \mathbf x_l = \sum_{k=1}^3 \lambda_{lk}\,\mathbf x_{t_l k}.

Nobody has to type that table: :func:`calibrate_landmarks` renders the model itself (random
identities, expressions, head poses and lights, with the landmark-guided albedo of
:func:`nerf_edu.avatar.ict.face_albedo`), runs the detector on each render, casts the ray
through every detected point onto the mesh that was rendered — whose geometry is known
exactly — and reads off the triangle and barycentric coordinates of the hit. Mapped to the
neutral mesh, the hits of one landmark over all renders cluster; their robust mean, snapped
back onto the surface, is the landmark's place, and their spread (millimetres) says how firmly
the detector holds it there: the contour of the jaw slides with the pose, the corner of an eye
does not. The fit weights each landmark by that spread.

The result, a :class:`LandmarkEmbedding`, depends only on the model and the detector, so it is
computed once and cached (:func:`landmark_embedding`).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nerf_edu.avatar.ict import ICTModel, face_albedo

__all__ = ["CALIBRATION_REGIONS", "LandmarkEmbedding", "calibrate_landmarks",
           "landmark_embedding"]

#: What the calibration renders draw: the closed head and the inside of the mouth.
CALIBRATION_REGIONS = ("face", "head_neck", "eyeball_left", "eyeball_right", "mouth_socket",
                       "gums_tongue", "teeth")
#: Bump when the calibration changes, so that cached embeddings are made again.
_VERSION = 1


@dataclass(frozen=True)
class LandmarkEmbedding:
    r"""The place of each detector landmark on the model: ``triangle`` (L,) ids into the
    model's triangles, ``barycentric`` (L, 3), ``spread`` (L,) metres — the RMS distance, in
    the image plane at the head's depth, between the detected landmark and that place
    projected, over the calibration renders —, ``hit_rate`` (L,) the fraction of renders in
    which the landmark's ray hit the head, ``views`` how many renders the detector read."""

    triangle: np.ndarray
    barycentric: np.ndarray
    spread: np.ndarray
    hit_rate: np.ndarray
    views: int

    def __len__(self) -> int:
        return len(self.triangle)

    def points(self, vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
        r""":math:`\mathbf x_l = \sum_k \lambda_{lk}\mathbf x_{t_l k}` (L, 3) on a mesh of the
        model's topology (``vertices`` (V, 3) or (..., V, 3))."""
        corners = np.asarray(vertices)[..., triangles[self.triangle], :]  # (..., L, 3, 3)
        return np.einsum("lk,...lkc->...lc", self.barycentric, corners)

    def weights(self, floor: float = 0.002) -> np.ndarray:
        r"""Per-landmark weights :math:`w_l = 1 / (1 + (s_l / s_0)^2)` from the spread
        :math:`s_l` (``floor`` :math:`s_0` metres: below it a landmark counts fully)."""
        return 1.0 / (1.0 + (self.spread / floor) ** 2) * np.clip(self.hit_rate / 0.5, 0, 1)


def _model_key(model: ICTModel, **params) -> str:
    h = hashlib.sha1()
    for array in (model.vertices, model.triangles, model.triangle_region):
        h.update(np.ascontiguousarray(array).tobytes())
    h.update(json.dumps({"v": _VERSION, **params}, sort_keys=True).encode())
    try:
        import mediapipe

        h.update(mediapipe.__version__.encode())
    except ImportError:
        pass
    return h.hexdigest()[:16]


def _random_pose(rng: np.random.Generator) -> np.ndarray:
    from nerf_edu.avatar.head import euler_rotation

    return euler_rotation(rng.uniform([-0.35, -0.75, -0.2], [0.35, 0.75, 0.2]))


def calibrate_landmarks(model: ICTModel, *, n_views: int = 48, size: int = 256, seed: int = 0,
                        detector=None, progress=None) -> LandmarkEmbedding:
    """Render ``model`` ``n_views`` times at ``size``² px and place the detector's landmarks
    on it (see the module docstring). ``detector`` a
    :class:`~nerf_edu.track.landmarks.LandmarkDetector` (default: a new one); ``progress``
    wraps the loop over renders."""
    from nerf_edu.avatar.groundtruth import ray_caster, render_mesh
    from nerf_edu.avatar.scene import frame_camera
    from nerf_edu.track.landmarks import N_LANDMARKS, FaceBox, LandmarkDetector

    rng = np.random.default_rng(seed)
    used, triangles, triangle_ids = model.submesh(CALIBRATION_REGIONS)
    albedo = face_albedo(model, used, seed=seed)
    head = model.submesh(("face", "head_neck"))[0]
    own = detector is None
    detector = detector or LandmarkDetector()
    neutral = model.vertices[used]
    hits = np.full((n_views, N_LANDMARKS, 3), np.nan)
    regions = np.full((n_views, N_LANDMARKS), -1, dtype=np.int64)
    rendered = []  # (detected points, posed vertices, intrinsics, c2w) of each view read
    views = 0
    jaw = [i for i, n in enumerate(model.expression_names) if n.startswith(("jaw", "mouth"))]
    loop = range(n_views) if progress is None else progress(range(n_views))
    try:
        for view in loop:
            beta = rng.normal(0.0, 0.8, model.n_identities)
            e = np.zeros(model.n_expressions)
            active = rng.choice(model.n_expressions, size=4, replace=False)
            e[active] = rng.uniform(0.0, 0.6, size=4)
            if jaw and rng.uniform() < 0.5:
                e[rng.choice(jaw)] = rng.uniform(0.2, 0.8)
            shape = model.shape(beta, e)[used]
            pivot = shape.mean(0)
            verts = (shape - pivot) @ _random_pose(rng).T + pivot
            intrinsics, c2w = frame_camera(model.vertices[head], size,
                                           distance=rng.uniform(0.6, 1.2))
            light = rng.normal(size=3) * [0.6, 0.4, 0.3] + [0.0, 0.3, 1.0]
            frame = render_mesh(verts, triangles, albedo, intrinsics, c2w, light=light,
                                ambient=rng.uniform(0.3, 0.5), supersample=2)
            rgb = (np.clip(frame.rgb * frame.alpha[..., None]
                           + (1 - frame.alpha[..., None]) * rng.uniform(0.2, 0.9, 3), 0, 1)
                   * 255 + 0.5).astype(np.uint8)
            box = FaceBox(0.2 * size, 0.15 * size, 0.8 * size, 0.85 * size)
            points = detector.landmarks(rgb, box)
            if points is None:
                continue
            views += 1
            rendered.append((view, points, verts, intrinsics, c2w))
            # the ray through each landmark (pixel units, centres at +0.5) onto the mesh
            cam = np.stack([(points[:, 0] - intrinsics.cx) / intrinsics.fx,
                            -(points[:, 1] - intrinsics.cy) / intrinsics.fy,
                            -np.ones(len(points))], -1)
            d = cam @ np.asarray(c2w)[:3, :3].T
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            o = np.broadcast_to(np.asarray(c2w)[:3, 3], d.shape)
            loc, ray, tri = ray_caster(verts, triangles).intersects_location(
                o, d, multiple_hits=False)
            if not len(ray):
                continue
            import trimesh

            bary = np.clip(trimesh.triangles.points_to_barycentric(verts[triangles[tri]], loc),
                           0, 1)
            bary /= bary.sum(1, keepdims=True)
            hits[view, ray] = np.einsum("nk,nkc->nc", bary, neutral[triangles[tri]])
            regions[view, ray] = model.triangle_region[triangle_ids[tri]]
    finally:
        if own:
            detector.close()
    emb = _embed(model, used, triangles, triangle_ids, hits, regions, views)
    # how far, in the image, the detector strays from that place: pixels at the head's depth
    # turned into metres on the face
    remap = np.full(len(model.vertices), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    local_tri = remap[model.triangles[emb.triangle]]
    err = np.full((len(rendered), len(emb)), np.nan)
    for k, (_, points, verts, intrinsics, c2w) in enumerate(rendered):
        x = np.einsum("lk,lkc->lc", emb.barycentric, verts[local_tri])
        cam = (x - np.asarray(c2w)[:3, 3]) @ np.asarray(c2w)[:3, :3]
        depth = -cam[:, 2]
        u = intrinsics.cx + intrinsics.fx * cam[:, 0] / depth
        v = intrinsics.cy - intrinsics.fy * cam[:, 1] / depth
        err[k] = np.hypot(u - points[:, 0], v - points[:, 1]) * depth / intrinsics.fx
    spread = np.sqrt(np.nanmean(err**2, axis=0)) if len(rendered) else emb.spread
    return LandmarkEmbedding(emb.triangle, emb.barycentric, spread, emb.hit_rate, emb.views)


def _embed(model, used, triangles, triangle_ids, hits, regions, views) -> LandmarkEmbedding:
    """Each landmark's robust mean hit (the median, then the mean of the hits within 3 MADs),
    snapped onto the triangles of the region most of its hits are on; ``spread`` here is the
    RMS 3-D distance of the hits from it (the caller replaces it by the image-plane one)."""
    from nerf_edu.avatar.bvh import make_bvh

    n = hits.shape[1]
    neutral = model.vertices[used]
    points = np.zeros((n, 3))
    spread = np.full(n, np.inf)
    hit_rate = np.isfinite(hits[..., 0]).sum(0) / max(views, 1)
    region_of = np.zeros(n, dtype=np.int64)
    for landmark in range(n):
        h = hits[:, landmark]
        ok = np.isfinite(h[:, 0])
        if not ok.any():
            region_of[landmark] = -1
            continue
        h = h[ok]
        median = np.median(h, axis=0)
        dist = np.linalg.norm(h - median, axis=1)
        mad = np.median(dist) + 1e-6
        inliers = h[dist <= 3 * 1.4826 * mad]
        points[landmark] = inliers.mean(0)
        spread[landmark] = np.sqrt(((h - points[landmark]) ** 2).sum(1).mean())
        values, counts = np.unique(regions[ok, landmark], return_counts=True)
        region_of[landmark] = values[np.argmax(counts)]
    triangle = np.zeros(n, dtype=np.int64)
    bary = np.full((n, 3), 1 / 3)
    for region in np.unique(region_of):
        members = np.flatnonzero(region_of == region)
        if region < 0:  # never hit: pin to the nose tip with zero weight (hit rate 0)
            pick = np.flatnonzero(model.triangle_region[triangle_ids] == 0)[:1]
            triangle[members] = triangle_ids[pick[0]]
            continue
        local = np.flatnonzero(model.triangle_region[triangle_ids] == region)
        index = make_bvh(neutral, triangles[local])
        res = index.query(points[members])
        triangle[members] = triangle_ids[local[res.triangle]]
        bary[members] = res.barycentric
    return LandmarkEmbedding(triangle, bary, spread, hit_rate, int(views))


def landmark_embedding(model: ICTModel, *, cache_dir: str | Path | None = None,
                       progress=None, **params) -> LandmarkEmbedding:
    """:func:`calibrate_landmarks` of ``model``, cached under ``cache_dir`` (default
    ``scene_cache_dir()/track``) by a hash of the model's mesh, the parameters and the
    detector's version; a damaged cache file is made again."""
    from nerf_edu.data.scenes import scene_cache_dir

    folder = Path(cache_dir) if cache_dir is not None else scene_cache_dir() / "track"
    path = folder / f"landmarks-{_model_key(model, **params)}.npz"
    if path.is_file():
        try:
            with np.load(path, allow_pickle=False) as z:
                return LandmarkEmbedding(z["triangle"], z["barycentric"], z["spread"],
                                         z["hit_rate"], int(z["views"]))
        except (OSError, ValueError, KeyError):
            pass
    emb = calibrate_landmarks(model, progress=progress, **params)
    folder.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{np.random.randint(1 << 30)}.tmp.npz")
    np.savez(tmp, triangle=emb.triangle, barycentric=emb.barycentric, spread=emb.spread,
             hit_rate=emb.hit_rate, views=emb.views)
    tmp.replace(path)
    return emb
