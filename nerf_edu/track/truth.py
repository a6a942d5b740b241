r"""How far a tracked sequence is from the truth, when the truth is known: a video the package
rendered itself.

:func:`render_video` writes the frames of an INSTA folder made by
:func:`nerf_edu.avatar.ict.make_ict_scene` (every mesh, expression and camera known) as a
folder of images over a plain wall — a video for :func:`~nerf_edu.track.pipeline.track_video`.
:func:`compare_with_truth` then puts each tracked mesh beside the true one **in the camera's
frame** (a crop moves no camera, so the two cameras agree) and measures, over the vertices of
the face region that both meshes have:

- the **RMS distance** of the tracked vertices from the true ones (millimetres): what the
  tracker got wrong, all told;
- the **rotation** between the two (the best rotation between the two point sets, Kabsch):
  the head's pose error (degrees);
- the **inconsistency**: the error expressed in the true head's own frame, minus its mean over
  the sequence (RMS, millimetres). A tracker that is wrong by the same rigid motion in every
  frame is consistent — an avatar trained on it is merely shifted — while one that errs
  differently from frame to frame makes the avatar blur; this is the number that matters to
  it.

Smaller still, :func:`synthetic_landmark_model` and :func:`synthetic_landmarks` make a
morphable point set and exact projections of it, for checking the fit alone.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

__all__ = ["compare_with_truth", "frames_in_order", "kabsch", "render_video",
           "synthetic_landmark_model", "synthetic_landmarks"]


def frames_in_order(root: str | Path) -> list[dict]:
    """The frame entries of an INSTA folder's train and test splits, in frame order."""
    root = Path(root)
    entries = []
    for split in ("train", "test"):
        entries += json.loads((root / f"transforms_{split}.json").read_text())["frames"]
    return sorted(entries, key=lambda f: f["file_path"])


def render_video(scene: str | Path, out: str | Path, wall=(0.62, 0.60, 0.58)) -> Path:
    """The frames of the INSTA folder ``scene`` composited over a plain ``wall`` colour, as
    ``out/0000.png`` …: a video with known meshes and camera."""
    from PIL import Image

    scene, out = Path(scene), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    colour = np.asarray(wall, dtype=np.float64)
    for k, entry in enumerate(frames_in_order(scene)):
        rgba = np.asarray(Image.open(scene / entry["file_path"])).astype(np.float64) / 255
        rgb = rgba[..., :3] * rgba[..., 3:] + (1 - rgba[..., 3:]) * colour
        Image.fromarray((rgb * 255 + 0.5).astype(np.uint8)).save(out / f"{k:04d}.png")
    return out


def kabsch(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    r"""The rotation :math:`R` that best maps the centred point set ``a`` (N, 3) onto ``b``:
    :math:`\min_R \sum_i \lVert R(\mathbf a_i - \bar{\mathbf a}) - (\mathbf b_i -
    \bar{\mathbf b})\rVert^2`, by the SVD of the cross-covariance (Kabsch 1976)."""
    a0, b0 = a - a.mean(0), b - b.mean(0)
    U, _, Vt = np.linalg.svd(b0.T @ a0)
    return U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt


def _in_camera(world: np.ndarray, entry: dict) -> np.ndarray:
    r"""World points (N, 3) in the frame of the camera of a frame ``entry`` (its camera-to-world
    ``transform_matrix``): :math:`R^\top(\mathbf x - \mathbf t)`."""
    c2w = np.asarray(entry["transform_matrix"], dtype=np.float64)
    return (world - c2w[:3, 3]) @ c2w[:3, :3]


def compare_with_truth(tracked: str | Path, truth: str | Path, model, *,
                       region: str = "face") -> dict:
    """Per-frame errors of the tracked INSTA folder ``tracked`` against ``truth`` (the folder
    it was rendered from), over the vertices of ``region`` that both meshes hold (``model``:
    the :class:`~nerf_edu.avatar.ict.ICTModel` both were made from; see the module
    docstring): ``rms_mm`` (T,), ``rotation_deg`` (T,), and ``inconsistency_mm`` (one
    number); the frames must match one to one."""
    from nerf_edu.avatar.ict import DEFAULT_REGIONS
    from nerf_edu.avatar.insta import read_obj
    from nerf_edu.track.pipeline import output_mesh

    tracked, truth = Path(tracked), Path(truth)
    truth_ids = model.submesh(DEFAULT_REGIONS)[0]
    track_ids = output_mesh(model)[0]
    wanted = np.unique(model.triangles[model.region_mask((region,))])
    common = np.intersect1d(np.intersect1d(wanted, track_ids), truth_ids)
    at_truth, at_track = np.searchsorted(truth_ids, common), np.searchsorted(track_ids, common)
    ours, theirs = frames_in_order(tracked), frames_in_order(truth)
    if len(ours) != len(theirs):
        raise ValueError(f"compare_with_truth: {len(ours)} tracked frames, {len(theirs)} true "
                         f"ones; compare sequences of the same frames")
    rms, angles, local = [], [], []
    for mine, real in zip(ours, theirs, strict=True):
        v_true = _in_camera(read_obj(truth / real["mesh_path"])[0][at_truth], real)
        v_mine = _in_camera(read_obj(tracked / mine["mesh_path"])[0][at_track], mine)
        d = v_mine - v_true
        rms.append(float(np.sqrt((d**2).sum(1).mean()) * 1e3))
        R = kabsch(v_true, v_mine)
        angles.append(float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))))
        # the error in the true head's frame (its rotation from the neutral mesh)
        head = kabsch(model.vertices[common], v_true)
        local.append(d @ head)
    local = np.asarray(local)
    spread = local - local.mean(0)
    return {"rms_mm": np.asarray(rms), "rotation_deg": np.asarray(angles),
            "inconsistency_mm": float(np.sqrt((spread**2).sum(-1).mean()) * 1e3),
            "vertices": len(common)}


def synthetic_landmark_model(seed: int = 0, n_landmarks: int = 120, n_identities: int = 12,
                             n_expressions: int = 8):
    """A morphable point set the size of a face (metres; a
    :class:`~nerf_edu.track.fit.LandmarkModel`): landmarks on the front of an ellipsoid,
    smooth random identity and expression shapes (a few millimetres each), weight 1."""
    from nerf_edu.track.fit import LandmarkModel

    rng = np.random.default_rng(seed)
    theta = rng.uniform(-1.2, 1.2, n_landmarks)
    phi = rng.uniform(-1.0, 1.0, n_landmarks)
    mean = np.stack([0.075 * np.sin(theta) * np.cos(phi), 0.10 * np.sin(phi),
                     0.09 * np.cos(theta) * np.cos(phi)], -1)

    def shapes(k, scale):
        freq = rng.normal(size=(k, 3, 3)) * 20.0
        amp = rng.normal(size=(k, 3)) * scale
        return np.einsum("kc,lk->lck", amp, np.cos(np.einsum("lj,kcj->lk", mean, freq)))

    return LandmarkModel(mean, shapes(n_identities, 0.004), shapes(n_expressions, 0.006),
                         np.ones(n_landmarks))


def synthetic_landmarks(model, n: int, focal: float, seed: int = 1,
                        identity_scale: float = 1.0):
    """Exact projections (n, L, 2) of ``model``'s landmarks over a random ``n``-frame sequence
    (:func:`nerf_edu.avatar.sequence.random_sequence`) at 0.6 m in front of a camera of focal
    length ``focal`` and principal point (128, 128), identity weights drawn with standard
    deviation ``identity_scale``; returns ``(points, centre, truth)`` with ``truth`` the
    poses ``R``, ``T`` (model → OpenCV camera), ``identity`` and ``expression``."""
    from nerf_edu.avatar.sequence import random_sequence
    from nerf_edu.track.fit import project, so3_exp

    rng = np.random.default_rng(seed)
    beta = rng.normal(0.0, identity_scale, model.identity.shape[-1])
    seq = random_sequence(n, model.expression.shape[-1], seed=seed)
    R = so3_exp(seq.rotations) @ np.diag([1.0, -1.0, -1.0])  # facing the camera
    T = np.array([0.0, 0.0, 0.6]) + seq.translations
    centre = np.array([128.0, 128.0])
    u = project(np.einsum("tij,tlj->tli", R, model.points(beta, seq.expressions))
                + T[:, None], focal, centre)
    return u, centre, {"R": R, "T": T, "identity": beta, "expression": seq.expressions}
