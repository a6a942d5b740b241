"""The ICT face model (ICT-FaceKit, MIT): the morphable model the tracker fits, and the head
the avatar scenes render.

This is how a user brings a head of their own. The model is read from the path the user gives
(nothing of it is copied into the project), in either of two forms:

- a **numpy archive** (``.npz``): ``vertices`` (V, 3) in **centimetres**, +y up, face towards
  +z; ``triangles``; ``triangle_region`` / ``region_names``; ``expression_names`` /
  ``expression_deltas`` (K, V, 3); optionally ``identity_names`` / ``identity_deltas``
  (N, V, 3) and ``landmarks_multipie68`` (68,) vertex ids. The light archive has 16 expressions
  and 8 identities, the full one 53 and 100 with the landmarks;
- ICT-FaceKit's own **``FaceXModel`` folder** (``git clone https://github.com/ICT-VGL/ICT-FaceKit``):
  ``generic_neutral_mesh.obj`` (quads and triangles, split here as the archive splits them),
  one OBJ per expression and per identity (``identity000.obj`` …, whole meshes: a shape's
  offsets are its vertices minus the neutral ones) and ``vertex_indices.json`` (the names of the
  53 expressions and the 68 landmark vertex ids). Its regions are the polygon ranges of
  ICT-FaceKit's README (:data:`FACEX_REGIONS`).

A posed mesh is :math:`\\bar{\\mathbf x} + \\sum_j \\beta_j I_j + \\sum_k e_k \\Delta_k`
(identity weights :math:`\\beta`, unit-variance principal components; expression weights
:math:`e \\in [0, 1]`) — converted here to metres (:class:`ICTModel`).

For rendering (:func:`load_ict_model`, a :class:`~nerf_edu.avatar.head.HeadModel`) only the
closed parts are kept (face, head_neck, eyeballs by default); the inner mouth, teeth and eye
helper meshes are open surfaces that a camera outside the head mostly cannot see. The
albedo is procedural (the model has none): skin with mottling, darker hair on the cranium, red
lips and dark brows found from where the pucker and brow blendshapes move the skin, and eyes
with iris and pupil.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nerf_edu.avatar.head import HeadModel, wave_noise
from nerf_edu.data.errors import DatasetError

__all__ = ["DEFAULT_REGIONS", "FACEX_REGIONS", "ICTModel", "face_albedo", "load_ict_model",
           "make_ict_scene", "read_ict_model"]

DEFAULT_REGIONS = ("face", "head_neck", "eyeball_left", "eyeball_right")
_KEYS = ("vertices", "triangles", "triangle_region", "region_names", "expression_names",
         "expression_deltas")
#: The geometries of ICT-FaceKit's mesh and how many polygons each has, in the order of
#: ``generic_neutral_mesh.obj`` (the table "Face Model Topology" of ICT-FaceKit's README).
FACEX_REGIONS: tuple[tuple[str, int], ...] = (
    ("face", 9230), ("head_neck", 1914), ("mouth_socket", 2082), ("eye_socket_left", 404),
    ("eye_socket_right", 404), ("gums_tongue", 2972), ("teeth", 4490), ("eyeball_left", 1598),
    ("eyeball_right", 1598), ("lacrimal_left", 163), ("lacrimal_right", 163),
    ("eye_blend_left", 15), ("eye_blend_right", 15), ("eye_occlusion_left", 128),
    ("eye_occlusion_right", 128), ("eyelashes_left", 540), ("eyelashes_right", 540),
)


@dataclass(frozen=True)
class ICTModel:
    r"""The whole morphable model, in metres (all regions, the model's own vertex order).

    ``vertices`` (V, 3) the generic neutral mesh; ``triangles`` (F, 3); ``triangle_region``
    (F,) index into ``region_names``; ``expression_deltas`` (K, V, 3) and ``identity_deltas``
    (N, V, 3) float32 offsets; ``landmarks68`` (68,) vertex ids of the Multi-PIE landmarks or
    None; ``source`` the path it was read from.

    >>> m = ICTModel(np.zeros((3, 3)), np.array([[0, 1, 2]]), np.zeros(1, np.int16),
    ...              ("face",), ("jawOpen",), np.ones((1, 3, 3), np.float32), (),
    ...              np.zeros((0, 3, 3), np.float32), None, Path("x"))
    >>> m.shape(expression=[0.5])[0].tolist()
    [0.5, 0.5, 0.5]
    """

    vertices: np.ndarray
    triangles: np.ndarray
    triangle_region: np.ndarray
    region_names: tuple[str, ...]
    expression_names: tuple[str, ...]
    expression_deltas: np.ndarray
    identity_names: tuple[str, ...]
    identity_deltas: np.ndarray
    landmarks68: np.ndarray | None
    source: Path

    @property
    def n_identities(self) -> int:
        return len(self.identity_names)

    @property
    def n_expressions(self) -> int:
        return len(self.expression_names)

    def shape(self, identity=None, expression=None) -> np.ndarray:
        r""":math:`\bar{\mathbf x} + \sum_j \beta_j I_j + \sum_k e_k \Delta_k` (V, 3), metres;
        ``identity`` (N,) and ``expression`` (K,) weights (None: all zero)."""
        x = self.vertices.copy()
        for weights, deltas in ((identity, self.identity_deltas),
                                (expression, self.expression_deltas)):
            if weights is not None:
                w = np.asarray(weights, dtype=np.float64)
                if w.shape != deltas.shape[:1]:
                    raise ValueError(f"ICTModel.shape: expected {deltas.shape[0]} weights, got "
                                     f"shape {w.shape}")
                x += np.tensordot(w, deltas, axes=1)
        return x

    def region_mask(self, regions) -> np.ndarray:
        """(F,) bool: the triangles of ``regions`` (names from ``region_names``)."""
        unknown = [r for r in regions if r not in self.region_names]
        if unknown:
            raise DatasetError(f"{self.source}: region_names: no region {unknown}; choose from "
                               f"{list(self.region_names)}")
        return np.isin(self.triangle_region, [self.region_names.index(r) for r in regions])

    def submesh(self, regions=DEFAULT_REGIONS) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(vertex_ids (V',), triangles (F', 3), triangle_ids (F',))``: the model's vertices
        the triangles of ``regions`` use, those triangles renumbered into them (zero-area ones
        dropped), and their ids among the model's triangles."""
        ids = np.flatnonzero(self.region_mask(regions))
        used = np.unique(self.triangles[ids])
        remap = np.full(len(self.vertices), -1, dtype=np.int64)
        remap[used] = np.arange(len(used))
        tri = remap[self.triangles[ids]]
        v = self.vertices[used]
        a, b, c = (v[tri[:, k]] for k in range(3))
        good = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1) > 1e-14
        return used, tri[good], ids[good]


def read_ict_model(path: str | os.PathLike) -> ICTModel:
    """Read the ICT face model at ``path``: a ``.npz`` archive or ICT-FaceKit's ``FaceXModel``
    folder (see the module docstring); metres. Every problem is one
    :class:`~nerf_edu.data.DatasetError` that names the file, the field and the fix."""
    path = Path(path)
    if path.is_dir():
        return _read_facex_folder(path)
    if not path.is_file():
        raise DatasetError(f"{path}: not found; give the ICT face model: ict_face_full.npz, or "
                           f"the FaceXModel folder of ICT-FaceKit (git clone "
                           f"https://github.com/ICT-VGL/ICT-FaceKit)")
    try:
        data = np.load(path, allow_pickle=False)
        files = set(data.files)
    except (OSError, ValueError) as err:
        raise DatasetError(f"{path}: not a numpy .npz archive ({err}); give ict_face_model.npz "
                           f"or ict_face_full.npz") from None
    for key in _KEYS:
        if key not in files:
            raise DatasetError(f"{path}: {key}: missing; the ICT archive has {', '.join(_KEYS)}")
    vertices = np.asarray(data["vertices"], dtype=np.float64)
    n_v = len(vertices)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or not np.isfinite(vertices).all():
        raise DatasetError(f"{path}: vertices: expected finite (V, 3), got {vertices.shape}; "
                           f"rewrite the archive")

    def deltas(key: str) -> np.ndarray:
        d = np.asarray(data[key], dtype=np.float32)
        if d.ndim != 3 or d.shape[1:] != (n_v, 3) or not np.isfinite(d).all():
            raise DatasetError(f"{path}: {key}: expected finite (K, {n_v}, 3), got {d.shape}; "
                               f"rewrite the archive")
        return d / np.float32(100.0)

    has_id = "identity_deltas" in files and "identity_names" in files
    landmarks = (np.asarray(data["landmarks_multipie68"], dtype=np.int64)
                 if "landmarks_multipie68" in files else None)
    if landmarks is not None and (landmarks.min() < 0 or landmarks.max() >= n_v):
        raise DatasetError(f"{path}: landmarks_multipie68: vertex ids out of range 0..{n_v - 1}; "
                           f"rewrite the archive")
    return _model(path, vertices / 100.0, data["triangles"], data["triangle_region"],
                  data["region_names"], data["expression_names"], deltas("expression_deltas"),
                  data["identity_names"] if has_id else (),
                  deltas("identity_deltas") if has_id else np.zeros((0, n_v, 3), np.float32),
                  landmarks)


def _model(path, vertices, triangles, region, region_names, expression_names, expression_deltas,
           identity_names, identity_deltas, landmarks) -> ICTModel:
    triangles = np.asarray(triangles, dtype=np.int64)
    region = np.asarray(region, dtype=np.int16)
    region_names = tuple(str(n) for n in region_names)
    if triangles.ndim != 2 or triangles.shape[1] != 3 or triangles.min() < 0 or \
            triangles.max() >= len(vertices):
        raise DatasetError(f"{path}: triangles: expected (F, 3) vertex ids in "
                           f"0..{len(vertices) - 1}; rewrite the model")
    if region.shape != (len(triangles),) or region.min() < 0 or region.max() >= len(region_names):
        raise DatasetError(f"{path}: triangle_region: expected one region id per triangle in "
                           f"0..{len(region_names) - 1}; rewrite the model")
    names = tuple(str(n) for n in expression_names)
    if len(names) != len(expression_deltas):
        raise DatasetError(f"{path}: expression_names: {len(names)} names for "
                           f"{len(expression_deltas)} shapes; give one name per shape")
    return ICTModel(vertices, triangles, region, region_names, names, expression_deltas,
                    tuple(str(n) for n in identity_names), identity_deltas, landmarks, path)


_V_LINE = re.compile(rb"^v\s+(\S+)\s+(\S+)\s+(\S+)", re.M)


def _obj_vertices(path: Path) -> np.ndarray:
    """The ``v`` records of an OBJ file as (V, 3) float64 (faces and texture coordinates are
    not read: every shape of the model shares the neutral mesh's topology)."""
    try:
        text = path.read_bytes()
    except OSError as err:
        raise DatasetError(f"{path}: cannot read ({err.strerror}); check the FaceXModel "
                           f"folder") from None
    try:
        return np.array(_V_LINE.findall(text), dtype=np.float64).reshape(-1, 3)
    except ValueError:
        raise DatasetError(f"{path}: v records: not three numbers each; re-download the "
                           f"file") from None


def _read_facex_folder(folder: Path) -> ICTModel:
    from nerf_edu.avatar.insta import read_obj

    index_file = folder / "vertex_indices.json"
    neutral_file = folder / "generic_neutral_mesh.obj"
    for f in (neutral_file, index_file):
        if not f.is_file():
            raise DatasetError(f"{f}: not found; point --ict at ICT-FaceKit's FaceXModel folder "
                               f"(it holds generic_neutral_mesh.obj, vertex_indices.json and "
                               f"one OBJ per shape)")
    try:
        index = json.loads(index_file.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise DatasetError(f"{index_file}: not valid JSON ({err}); re-download it") from None
    names = index.get("expressions") if isinstance(index, dict) else None
    if not isinstance(names, list) or not names:
        raise DatasetError(f"{index_file}: expressions: missing or empty; re-download it")
    vertices, triangles = read_obj(neutral_file)
    region = _facex_regions(neutral_file)
    if len(region) != len(triangles):
        raise DatasetError(f"{neutral_file}: {len(triangles)} triangles, but ICT-FaceKit's "
                           f"regions describe {len(region)}; use the unmodified FaceXModel "
                           f"folder")

    def offsets(name: str) -> np.ndarray:
        v = _obj_vertices(folder / f"{name}.obj") if (folder / f"{name}.obj").is_file() else None
        if v is None:
            raise DatasetError(f"{folder / (name + '.obj')}: not found; the FaceXModel folder "
                               f"must hold one OBJ per shape")
        if v.shape != vertices.shape:
            raise DatasetError(f"{folder / (name + '.obj')}: {len(v)} vertices, the neutral "
                               f"mesh has {len(vertices)}; use the unmodified FaceXModel folder")
        return ((v - vertices) / 100.0).astype(np.float32)

    identities = sorted(p.stem for p in folder.glob("identity[0-9]*.obj"))
    landmarks = index.get("idx_to_landmark_verts")
    landmarks = np.asarray(landmarks, dtype=np.int64) if landmarks else None
    return _model(folder, vertices / 100.0, triangles, region, [r for r, _ in FACEX_REGIONS],
                  names, np.stack([offsets(n) for n in names]), identities,
                  (np.stack([offsets(n) for n in identities]) if identities
                   else np.zeros((0, len(vertices), 3), np.float32)), landmarks)


def _facex_regions(neutral_file: Path) -> np.ndarray:
    """The region of every triangle of ``generic_neutral_mesh.obj``: polygons in file order,
    a quad giving two triangles (as :func:`~nerf_edu.avatar.insta.read_obj` splits it)."""
    sides = [len(line.split()) - 1 for line in neutral_file.read_text().splitlines()
             if line.startswith("f ")]
    bounds = np.cumsum([0] + [n for _, n in FACEX_REGIONS])
    if len(sides) != bounds[-1]:
        return np.zeros(0, np.int16)
    polygon_region = np.searchsorted(bounds, np.arange(len(sides)), side="right") - 1
    return np.repeat(polygon_region, np.asarray(sides) - 2).astype(np.int16)


def load_ict_model(path: str | os.PathLike, *, regions=DEFAULT_REGIONS,
                   seed: int = 0, identity=None) -> HeadModel:
    """The ICT face model at ``path`` (an archive or the FaceXModel folder,
    :func:`read_ict_model`) as a renderable :class:`~nerf_edu.avatar.head.HeadModel` of
    ``regions``, metres: at its mean identity, or at ``identity`` (weights of its identity
    components, unit variance; fewer than it has: the rest are zero)."""
    model = read_ict_model(path)
    used, triangles, triangle_ids = model.submesh(regions)
    if identity is not None:
        beta = np.zeros(model.n_identities)
        given = np.asarray(identity, dtype=np.float64).reshape(-1)
        if len(given) > model.n_identities:
            raise ValueError(f"load_ict_model: {len(given)} identity weights, the model has "
                             f"{model.n_identities} identity shapes; give at most that many")
        beta[: len(given)] = given
        vertices = model.shape(beta)[used]
    else:
        vertices = model.vertices[used]
    deltas = model.expression_deltas[:, used].astype(np.float64)
    keep_ids = [model.region_names.index(r) for r in regions]
    region_local = np.array([keep_ids.index(r) for r in model.triangle_region[triangle_ids]],
                            dtype=np.int16)
    if model.landmarks68 is not None:
        albedo = face_albedo(model, used, seed=seed)
    else:
        albedo = _ict_albedo(vertices, deltas, model.expression_names, triangles, region_local,
                             regions, seed)
    top = vertices[:, 1].max()
    pivot = np.array([0.0, top - 0.22, vertices[:, 2].mean()])
    return HeadModel(vertices=vertices, triangles=triangles, expression_deltas=deltas,
                     expression_names=model.expression_names, albedo=albedo,
                     triangle_region=region_local, region_names=tuple(regions), pivot=pivot)


def _segment_distance(points: np.ndarray, polyline: np.ndarray, closed: bool) -> np.ndarray:
    """Distance (N,) of 2-D ``points`` (N, 2) to the polyline through ``polyline`` (M, 2)."""
    a = polyline if closed else polyline[:-1]
    b = np.roll(polyline, -1, axis=0) if closed else polyline[1:]
    ab = b - a
    t = np.clip(((points[:, None] - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-20), 0, 1)
    closest = a + t[..., None] * ab
    return np.linalg.norm(points[:, None] - closest, axis=-1).min(1)


def face_albedo(model: ICTModel, vertex_ids: np.ndarray | None = None, *,
                seed: int = 0) -> np.ndarray:
    """A procedural albedo (V', 3) for the vertices ``vertex_ids`` (default: all) of ``model``,
    laid out from the model's own 68 landmarks on its neutral mesh: lips inside the outer lip
    contour (landmarks 48–59), the mouth line along the inner one (60–67), brows along 17–26,
    a dark lash line along the eye contours (36–47), iris and pupil around each eyeball's
    front pole, hair on the cranium above the brows and behind, a dark mouth socket, pink
    gums and tongue, white teeth — the features a face detector reads, where the model says
    they are. Needs ``model.landmarks68``."""
    if model.landmarks68 is None:
        raise ValueError("face_albedo: the model has no landmarks_multipie68; use the full ICT "
                         "archive or the FaceXModel folder")
    rng = np.random.default_rng(seed)
    v = model.vertices
    ids = np.arange(len(v)) if vertex_ids is None else np.asarray(vertex_ids)
    lm = v[model.landmarks68]
    region = np.full(len(v), -1)
    region[model.triangles.reshape(-1)] = np.repeat(model.triangle_region, 3)
    names = model.region_names

    def of(name):
        return region == (names.index(name) if name in names else -2)

    normals = np.zeros_like(v)
    a, b, c = (v[model.triangles[:, k]] for k in range(3))
    face_n = np.cross(b - a, c - a)
    for k in range(3):
        np.add.at(normals, model.triangles[:, k], face_n)
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-30)
    tone = rng.uniform(0.75, 1.0)
    colour = np.tile(np.array([0.86, 0.63, 0.50]) * tone, (len(v), 1))
    colour *= (1 + 0.06 * wave_noise(v, rng, 48, 0.02)
               + 0.03 * wave_noise(v, rng, 48, 0.006))[:, None]
    front = of("face") & (normals[:, 2] > 0.2)
    xy = v[:, :2]
    from matplotlib.path import Path as Polygon

    lips = front & Polygon(lm[48:60, :2]).contains_points(xy)
    colour[lips] = np.array([0.72, 0.32, 0.34]) * tone
    colour[front & (_segment_distance(xy, lm[60:68, :2], True) < 0.0012)] = [0.25, 0.07, 0.08]
    hair_colour = np.array([0.20, 0.12, 0.07]) * rng.uniform(0.6, 1.4)
    for brow in (lm[17:22], lm[22:27]):
        raised = brow[:, :2] + [0.0, 0.002]
        colour[front & (_segment_distance(xy, raised, False) < 0.0035)] = hair_colour * 0.9
    for eye in (lm[36:42], lm[42:48]):
        colour[front & (_segment_distance(xy, eye[:, :2], True) < 0.0010)] = [0.12, 0.08, 0.07]
    iris_colour = np.array([0.30, 0.22, 0.12]) * rng.uniform(0.6, 1.4)
    for name in ("eyeball_left", "eyeball_right"):
        ball = of(name)
        if ball.any():
            pole = v[ball][np.argmax(v[ball][:, 2])]
            d = np.linalg.norm(v - pole, axis=1)
            colour[ball] = [0.93, 0.91, 0.88]
            colour[ball & (d < 0.0058)] = iris_colour
            colour[ball & (d < 0.0022)] = [0.03, 0.03, 0.03]
    top = v[of("head_neck") | of("face"), 1].max()
    cranium = of("head_neck") & ((v[:, 1] > lm[19, 1] + 0.035) |
                                 ((v[:, 2] < lm[30, 2] - 0.12) & (v[:, 1] > top - 0.13)))
    strands = 1 + 0.25 * wave_noise(v * [1.0, 0.15, 1.0], rng, 64, 0.004)
    colour[cranium] = hair_colour * strands[cranium, None]
    colour[of("mouth_socket")] = [0.35, 0.08, 0.10]
    colour[of("gums_tongue")] = [0.75, 0.35, 0.38]
    colour[of("teeth")] = [0.92, 0.90, 0.82]
    return np.clip(colour[ids], 0, 1)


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
    identity=None,
    show_progress: bool = True,
) -> Path:
    """The ICT head on a smooth random sequence, written in INSTA's layout to ``out_dir``
    (same driver and camera rules as :func:`nerf_edu.avatar.scene.make_head_scene`);
    ``identity``: weights of the model's identity shapes (None: its mean head)."""
    from nerf_edu.avatar.scene import write_sequence
    from nerf_edu.avatar.sequence import random_sequence

    model = load_ict_model(ict_npz_path, seed=seed, identity=identity)
    motion = random_sequence(n_frames, model.n_expressions, seed=seed)
    return write_sequence(out_dir, model, motion, size=size, n_test=n_test, n_val=n_val,
                          supersample=supersample, light_frame=light_frame,
                          extra={"scene": "ict-head", "seed": seed,
                                 "source": str(Path(ict_npz_path).name)},
                          show_progress=show_progress)
