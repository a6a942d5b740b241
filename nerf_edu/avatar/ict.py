"""The ICT face model (ICT-FaceKit light, MIT) as a :class:`~nerf_edu.avatar.head.HeadModel`.

This is how a user brings a head of their own: a neutral mesh plus per-vertex expression
offsets. The archive is read from the path the user gives (nothing of it is copied into the
project). Its keys (see its README): ``vertices`` (V, 3) in **centimetres**, +y up, face towards
+z; ``triangles``; ``triangle_region`` / ``region_names``; ``expression_names`` (16 ARKit-style
names, the order the built-in head uses); ``expression_deltas`` (16, V, 3). A posed mesh is
:math:`\\bar{\\mathbf x} + \\sum_k e_k \\Delta_k` — converted here to metres.

Only the closed parts are kept (face, head_neck, eyeballs by default); the inner mouth, teeth
and eye helper meshes are open surfaces that a camera outside the head mostly cannot see. The
albedo is procedural (the model has none): skin with mottling, darker hair on the cranium, red
lips and dark brows found from where the pucker and brow blendshapes move the skin, and eyes
with iris and pupil.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from nerf_edu.avatar.head import HeadModel, wave_noise
from nerf_edu.data.errors import DatasetError

__all__ = ["DEFAULT_REGIONS", "load_ict_model", "make_ict_scene"]

DEFAULT_REGIONS = ("face", "head_neck", "eyeball_left", "eyeball_right")
_KEYS = ("vertices", "triangles", "triangle_region", "region_names", "expression_names",
         "expression_deltas")


def load_ict_model(npz_path: str | os.PathLike, *, regions=DEFAULT_REGIONS,
                   seed: int = 0) -> HeadModel:
    """Read the ICT face model archive at ``npz_path`` and keep ``regions``; metres."""
    path = Path(npz_path)
    if not path.is_file():
        raise DatasetError(f"{path}: not found; give the path of ict_face_model.npz "
                           f"(e.g. ../shared/data/ict_face/ict_face_model.npz)")
    try:
        data = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as err:
        raise DatasetError(f"{path}: not a numpy .npz archive ({err}); give "
                           f"ict_face_model.npz") from None
    for key in _KEYS:
        if key not in data.files:
            raise DatasetError(f"{path}: {key}: missing; the ICT archive has {', '.join(_KEYS)}")
    names = [str(n) for n in data["region_names"]]
    unknown = [r for r in regions if r not in names]
    if unknown:
        raise DatasetError(f"{path}: region_names: no region {unknown}; choose from {names}")
    keep_ids = [names.index(r) for r in regions]
    tri_region = np.asarray(data["triangle_region"])
    keep = np.isin(tri_region, keep_ids)
    triangles = np.asarray(data["triangles"], dtype=np.int64)[keep]
    used = np.unique(triangles)
    remap = np.full(len(data["vertices"]), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    triangles = remap[triangles]
    vertices = np.asarray(data["vertices"], dtype=np.float64)[used] / 100.0
    deltas = np.asarray(data["expression_deltas"], dtype=np.float64)[:, used] / 100.0
    # Zero-area triangles (if any) carry no surface and have no frame: drop them.
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    good = area > 1e-14
    triangles, region = triangles[good], tri_region[keep][good]
    region_local = np.array([keep_ids.index(r) for r in region], dtype=np.int16)
    expression_names = tuple(str(n) for n in data["expression_names"])
    albedo = _ict_albedo(vertices, deltas, expression_names, triangles, region_local, regions,
                         seed)
    top = vertices[:, 1].max()
    pivot = np.array([0.0, top - 0.22, vertices[:, 2].mean()])
    return HeadModel(vertices=vertices, triangles=triangles, expression_deltas=deltas,
                     expression_names=expression_names, albedo=albedo,
                     triangle_region=region_local, region_names=tuple(regions), pivot=pivot)


def _ict_albedo(v, deltas, names, triangles, region, regions, seed) -> np.ndarray:
    rng = np.random.default_rng(seed)
    skin = np.array([0.84, 0.62, 0.50]) * rng.uniform(0.8, 1.0)
    c = np.tile(skin, (len(v), 1))
    c *= (1 + 0.06 * wave_noise(v, rng, 48, 0.02) + 0.03 * wave_noise(v, rng, 48, 0.006))[:, None]
    k = {n: i for i, n in enumerate(names)}

    def moved(name):
        m = np.linalg.norm(deltas[k[name]], axis=1) if name in k else np.zeros(len(v))
        return m / max(m.max(), 1e-12)

    lips = moved("mouthPucker") > 0.55
    c[lips] = [0.70, 0.27, 0.30]
    brows = ((moved("browDown_L") > 0.75) | (moved("browDown_R") > 0.75))
    hair_colour = np.array([0.20, 0.12, 0.07])
    c[brows] = hair_colour
    # Hair: above the forehead and on the back of the cranium.
    top, front = v[:, 1].max(), v[:, 2].max()
    hair = (v[:, 1] > top - 0.055) | ((v[:, 2] < front - 0.10) & (v[:, 1] > top - 0.13))
    strands = 1 + 0.25 * wave_noise(v * [1.0, 0.15, 1.0], rng, 64, 0.004)
    c[hair] = hair_colour * strands[hair, None]
    # Eyes: iris and pupil around each eyeball's most forward direction.
    for name in ("eyeball_left", "eyeball_right"):
        if name not in regions:
            continue
        ids = np.unique(triangles[region == regions.index(name)])
        centre = v[ids].mean(0)
        radius = np.linalg.norm(v[ids] - centre, axis=1).max()
        local = (v[ids] - centre) / radius
        angle = np.arccos(np.clip(local[:, 2], -1, 1))
        col = np.tile([0.93, 0.91, 0.88], (len(ids), 1))
        col[angle < 0.62] = [0.30, 0.22, 0.12]
        col[angle < 0.28] = [0.03, 0.03, 0.03]
        c[ids] = col
    return np.clip(c, 0, 1)


def make_ict_scene(
    out_dir: str | os.PathLike,
    ict_npz_path: str | os.PathLike,
    *,
    size: int = 128,
    n_frames: int = 100,
    n_test: int = 20,
    n_val: int = 5,
    seed: int = 0,
    supersample: int = 2,
    light_frame: str = "head",
    show_progress: bool = True,
) -> Path:
    """The ICT head on a smooth random sequence, written in INSTA's layout to ``out_dir``
    (same driver and camera rules as :func:`nerf_edu.avatar.scene.make_head_scene`)."""
    from nerf_edu.avatar.scene import write_sequence
    from nerf_edu.avatar.sequence import random_sequence

    model = load_ict_model(ict_npz_path, seed=seed)
    motion = random_sequence(n_frames, model.n_expressions, seed=seed)
    return write_sequence(out_dir, model, motion, size=size, n_test=n_test, n_val=n_val,
                          supersample=supersample, light_frame=light_frame,
                          extra={"scene": "ict-head", "seed": seed,
                                 "source": str(Path(ict_npz_path).name)},
                          show_progress=show_progress)
