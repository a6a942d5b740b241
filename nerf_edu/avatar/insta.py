"""INSTA's preprocessed-data layout, written and read by one loader.

INSTA (Zielonka, Bolkart, Thies 2023) trains on the output of its preprocessing (a face tracker,
matting and face parsing). Per subject, one folder::

    canonical.obj                 the tracked template in its canonical (neutral) pose
    transforms_{train,val,test}.json
    images/00000.png              RGBA, 8 bit; alpha = the matted head
    meshes/00000.obj              the tracked mesh of the frame (same topology as canonical.obj)
    flame/exp/00000.txt           expression coefficients, whitespace separated (first 16 used)
    depth/00000.png               uint16 depth; metres = value · integer_depth_scale
    seg_mask/00000.png            face-parsing labels (read from the red channel)

Each ``transforms_*.json`` has the camera at the top level — ``w``, ``h``, ``cx``, ``cy``,
``fl_x``, ``fl_y`` (pixels), ``camera_angle_x``, ``camera_angle_y`` (radians), ``x_fov``,
``y_fov`` (degrees, as instant-ngp spells them), ``integer_depth_scale`` (metres per depth
unit: 0.001 for millimetres) — and ``frames``, each with ``file_path``, ``transform_matrix``
(4×4 camera-to-world, OpenGL convention: the camera looks down −z), ``mesh_path``,
``exp_path``, ``depth_path`` and ``seg_mask_path``, relative to the folder. Frames are ordered
by ``mesh_path`` (INSTA sorts them so); the test split is the last frames of the sequence. Units
are metres (FLAME's). Names are zero-padded, so that sorting by name is sorting by frame.

Every problem with the files is a :class:`nerf_edu.data.DatasetError` whose one-line message
names the file, the field and the fix. As in :mod:`nerf_edu.data.transforms`, no file outside the
folder is read because a transforms file names it (``..``, an absolute path or a symbolic link
leading out): every path a frame lists is refused unless ``load_insta(..., allow_outside=True)``.
"""

from __future__ import annotations

import io
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nerf_edu.data.errors import DatasetError, where
from nerf_edu.render.rays import Intrinsics

__all__ = [
    "SPLITS",
    "InstaSplit",
    "camera_fields",
    "degenerate_triangles",
    "load_insta",
    "read_obj",
    "write_frame_files",
    "write_obj",
    "write_transforms",
]

SPLITS = ("train", "val", "test")
#: Depth PNGs store millimetres: metres = value · 0.001.
DEPTH_SCALE_MM = 0.001
#: How many expression coefficients INSTA uses.
N_EXPRESSIONS = 16


# --------------------------------------------------------------------------------------------
# OBJ
# --------------------------------------------------------------------------------------------


def write_obj(path: str | os.PathLike, vertices: np.ndarray, triangles: np.ndarray) -> Path:
    """Write a triangle mesh as OBJ (``v`` lines with micrometre precision for metres, 1-based
    ``f`` lines)."""
    path = Path(path)
    buf = io.StringIO()
    np.savetxt(buf, np.asarray(vertices, dtype=np.float64), fmt="v %.7f %.7f %.7f")
    np.savetxt(buf, np.asarray(triangles, dtype=np.int64) + 1, fmt="f %d %d %d")
    path.write_text(buf.getvalue())
    return path


def read_obj(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) float64 and triangles (F, 3) int64 of an OBJ file (``v`` and ``f``
    records; ``f`` entries may be ``i``, ``i/t``, ``i/t/n`` or ``i//n``, negative indices are
    relative, polygons are fan-triangulated; everything else is ignored).

    >>> import tempfile
    >>> p = Path(tempfile.mkdtemp()) / "t.obj"
    >>> _ = p.write_text("v 0 0 0\\nv 1 0 0\\nv 0 1 0\\nv 1 1 0\\nf 1/1 2/2 4/4 3/3\\n")
    >>> v, f = read_obj(p)
    >>> v.shape, f.tolist()
    ((4, 3), [[0, 1, 3], [0, 3, 2]])
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as err:
        raise DatasetError(
            f"{path}: cannot read the mesh ({err.strerror}); check the path") from None
    fast = _read_obj_simple(text)
    if fast is not None:
        vertices, triangles = fast
        return _check_mesh(path, vertices, triangles)
    verts: list[str] = []
    faces: list[list[int]] = []
    for number, line in enumerate(text.splitlines(), start=1):
        if line.startswith("v "):
            verts.append(line[2:])
        elif line.startswith("f "):
            try:
                ids = [int(tok.split("/")[0]) for tok in line[2:].split()]
            except ValueError:
                raise DatasetError(f"{path}: line {number}: face '{line.strip()}' is not a list "
                                   f"of vertex indices; write 'f i j k'") from None
            n = len(verts)
            ids = [i - 1 if i > 0 else n + i for i in ids]
            faces.extend([ids[0], ids[j], ids[j + 1]] for j in range(1, len(ids) - 1))
    try:
        vertices = np.array([row.split()[:3] for row in verts], dtype=np.float64).reshape(-1, 3)
    except ValueError:
        raise DatasetError(f"{path}: v records: not three numbers each; write 'v x y z'") from None
    triangles = np.array(faces, dtype=np.int64).reshape(-1, 3)
    return _check_mesh(path, vertices, triangles)


def _read_obj_simple(text: str):
    """Fast path for OBJ files made of 'v x y z' records followed by 'f i j k' records
    (positive indices), as :func:`write_obj` writes them; None when the file is anything else
    (the general reader then parses it, and explains what is wrong)."""
    split = text.find("\nf ")
    if not text.startswith("v ") or split < 0:
        return None
    vblock, fblock = text[: split + 1], text[split + 1:]
    n_v, n_f = vblock.count("\n"), fblock.count("\n") + (not fblock.endswith("\n"))
    if vblock.count("v ") != n_v or fblock.count("f ") != n_f or "/" in fblock or "#" in text:
        return None
    try:
        v = np.fromstring(vblock.replace("v ", " "), sep=" ")
        f = np.fromstring(fblock.replace("f ", " "), sep=" ", dtype=np.int64)
    except ValueError:  # malformed numbers: the general reader says where
        return None
    if v.size != 3 * n_v or f.size != 3 * n_f:
        return None
    return v.reshape(-1, 3), f.reshape(-1, 3) - 1


def _check_mesh(path: Path, vertices: np.ndarray, triangles: np.ndarray):
    if len(vertices) == 0 or len(triangles) == 0:
        raise DatasetError(f"{path}: no vertices or no faces; write a triangle mesh "
                           f"('v' and 'f' records)")
    if triangles.min() < 0 or triangles.max() >= len(vertices):
        raise DatasetError(f"{path}: f records: index out of range 1..{len(vertices)}; "
                           f"fix the face indices")
    if not np.isfinite(vertices).all():
        raise DatasetError(f"{path}: v records: contain NaN or inf; write finite coordinates")
    return vertices, triangles


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------


def camera_fields(intrinsics: Intrinsics) -> dict:
    """The top-level camera fields of an INSTA ``transforms_*.json`` for ``intrinsics``."""
    ax = 2 * math.atan(0.5 * intrinsics.w / intrinsics.fx)
    ay = 2 * math.atan(0.5 * intrinsics.h / intrinsics.fy)
    return {
        "w": int(intrinsics.w), "h": int(intrinsics.h),
        "cx": float(intrinsics.cx), "cy": float(intrinsics.cy),
        "fl_x": float(intrinsics.fx), "fl_y": float(intrinsics.fy),
        "camera_angle_x": ax, "camera_angle_y": ay,
        "x_fov": math.degrees(ax), "y_fov": math.degrees(ay),
        "integer_depth_scale": DEPTH_SCALE_MM,
    }


def frame_name(index: int) -> str:
    return f"{int(index):05d}"


def write_frame_files(
    root: str | os.PathLike,
    index: int,
    *,
    rgba: np.ndarray,
    depth: np.ndarray,
    seg: np.ndarray,
    vertices: np.ndarray,
    triangles: np.ndarray,
    expression: np.ndarray,
) -> dict:
    """Write one frame's files under ``root`` and return its ``frames[]`` entry (without
    ``transform_matrix``). ``rgba`` (H, W, 4) in [0, 1], ``depth`` (H, W) metres (0 = none),
    ``seg`` (H, W) uint8 labels, ``vertices`` (V, 3) metres, ``expression`` (K,)."""
    from PIL import Image

    root = Path(root)
    name = frame_name(index)
    for sub in ("images", "meshes", "flame/exp", "depth", "seg_mask"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    rgba8 = np.clip(np.round(np.asarray(rgba) * 255), 0, 255).astype(np.uint8)
    Image.fromarray(rgba8, mode="RGBA").save(root / "images" / f"{name}.png")
    depth_mm = np.clip(np.round(np.asarray(depth) / DEPTH_SCALE_MM), 0, 65535).astype(np.uint16)
    Image.fromarray(depth_mm).save(root / "depth" / f"{name}.png")
    labels = np.asarray(seg, dtype=np.uint8)
    Image.fromarray(np.stack([labels] * 3, axis=-1), mode="RGB").save(
        root / "seg_mask" / f"{name}.png")
    write_obj(root / "meshes" / f"{name}.obj", vertices, triangles)
    np.savetxt(root / "flame" / "exp" / f"{name}.txt", np.asarray(expression, float)[None],
               fmt="%.8f")
    return {
        "file_path": f"images/{name}.png",
        "mesh_path": f"meshes/{name}.obj",
        "exp_path": f"flame/exp/{name}.txt",
        "depth_path": f"depth/{name}.png",
        "seg_mask_path": f"seg_mask/{name}.png",
    }


def write_transforms(
    root: str | os.PathLike,
    intrinsics: Intrinsics,
    frames: list[dict],
    c2w: np.ndarray,
    *,
    n_test: int,
    n_val: int,
) -> dict[str, Path]:
    """Write ``transforms_{train,val,test}.json``: the last ``n_test`` frames are the test
    split, the val split is the first ``n_val`` of them (a quick held-out check during
    training), the rest is train. ``frames`` from :func:`write_frame_files`, ``c2w`` (N, 4, 4).
    """
    n = len(frames)
    if not 0 < n_test < n or not 0 <= n_val <= n_test:
        raise ValueError(f"write_transforms: need 0 < n_test < {n} frames and 0 <= n_val <= "
                         f"n_test, got n_test={n_test}, n_val={n_val}")
    entries = [dict(f, transform_matrix=np.asarray(m, float).tolist())
               for f, m in zip(frames, c2w, strict=True)]
    parts = {"train": entries[: n - n_test], "test": entries[n - n_test:],
             "val": entries[n - n_test: n - n_test + n_val]}
    out = {}
    for split, items in parts.items():
        path = Path(root) / f"transforms_{split}.json"
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps({**camera_fields(intrinsics), "frames": items}, indent=1))
        os.replace(tmp, path)
        out[split] = path
    return out


# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------


@dataclass
class InstaSplit:
    """One split of an INSTA folder, in memory.

    ``images`` (N, H, W, 3) float32 straight RGB in [0, 1]; ``alpha`` (N, H, W) float32;
    ``c2w`` (N, 4, 4) float64 camera-to-world (OpenGL); ``vertices`` (N, V, 3) float64 tracked
    meshes (metres); ``triangles`` (F, 3); ``canonical`` (V, 3) the canonical mesh's vertices;
    ``expressions`` (N, 16) float32; ``depth`` (N, H, W) float32 metres (0 = none) or None;
    ``seg`` (N, H, W) uint8 labels or None; ``frame_ids`` (N,) the frame numbers.
    """

    root: Path
    split: str
    intrinsics: Intrinsics
    c2w: np.ndarray
    images: np.ndarray
    alpha: np.ndarray
    vertices: np.ndarray
    triangles: np.ndarray
    canonical: np.ndarray
    expressions: np.ndarray
    depth: np.ndarray | None
    seg: np.ndarray | None
    frame_ids: np.ndarray

    def __len__(self) -> int:
        return len(self.images)

    def aabb(self, margin: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
        """Bounds of all tracked meshes of the split, grown by ``margin`` metres."""
        v = self.vertices.reshape(-1, 3)
        return v.min(0) - margin, v.max(0) + margin


def _number(value, file, field, *, positive=True) -> float:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or (positive and value <= 0):
        kind = "a positive number" if positive else "a finite number"
        raise DatasetError(f"{where(file, field)}: must be {kind}, got {value!r}; write {kind}")
    return float(value)


def _intrinsics(meta: dict, file: Path) -> Intrinsics:
    for key in ("w", "h"):
        if key not in meta:
            raise DatasetError(f"{where(file, key)}: missing; write the image size in pixels")
        value = meta[key]
        if isinstance(value, bool) or not (isinstance(value, (int, float)) and math.isfinite(value)
                                           and float(value).is_integer() and value > 0):
            raise DatasetError(f"{where(file, key)}: must be a positive integer, got {value!r}; "
                               f"write the image size in pixels as a JSON number")
    w, h = int(meta["w"]), int(meta["h"])

    def focal(axis: str, size: int) -> float | None:
        if f"fl_{axis}" in meta:
            return _number(meta[f"fl_{axis}"], file, f"fl_{axis}")
        if f"camera_angle_{axis}" in meta:
            angle = _number(meta[f"camera_angle_{axis}"], file, f"camera_angle_{axis}")
            return 0.5 * size / math.tan(0.5 * angle)
        if f"{axis}_fov" in meta:  # degrees, as instant-ngp spells it
            angle = math.radians(_number(meta[f"{axis}_fov"], file, f"{axis}_fov"))
            return 0.5 * size / math.tan(0.5 * angle)
        return None

    fx, fy = focal("x", w), focal("y", h)
    if fx is None and fy is None:
        raise DatasetError(f"{where(file, 'fl_x')}: no focal length (fl_x/fl_y, camera_angle_x "
                           f"or x_fov); write one")
    fx = fx if fx is not None else fy
    fy = fy if fy is not None else fx
    cx = _number(meta.get("cx", 0.5 * w), file, "cx", positive=False)
    cy = _number(meta.get("cy", 0.5 * h), file, "cy", positive=False)
    return Intrinsics(fx=fx, fy=fy, cx=cx, cy=cy, w=w, h=h)


def _matrix(value, file: Path, field: str) -> np.ndarray:
    try:
        m = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise DatasetError(f"{where(file, field)}: not a 4x4 list of numbers; write the "
                           f"camera-to-world matrix") from None
    if m.shape == (3, 4):
        m = np.vstack([m, [0, 0, 0, 1]])
    if m.shape != (4, 4):
        raise DatasetError(f"{where(file, field)}: shape {m.shape}, expected 4x4; write the "
                           f"camera-to-world matrix")
    if not np.isfinite(m).all():
        raise DatasetError(f"{where(file, field)}: contains NaN or inf; write a finite 4x4 "
                           f"matrix")
    if not np.allclose(m[3], [0, 0, 0, 1], atol=1e-6):
        raise DatasetError(f"{where(file, field)}: last row is {m[3].tolist()}, expected "
                           f"[0, 0, 0, 1]; write a rigid camera-to-world matrix")
    R = m[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-3 or np.linalg.det(R) < 0:
        raise DatasetError(f"{where(file, field)}: the 3x3 block is not a rotation (not "
                           f"orthonormal with det +1); write a rigid camera-to-world matrix")
    return m


def _first_line(err: BaseException) -> str:
    text = str(err).strip()
    return (text.splitlines() or [type(err).__name__])[0][:120]


def _existing(path: Path, file: Path, field: str, written: str) -> Path:
    if not path.is_file():
        raise DatasetError(f"{where(file, field)}: '{written}' does not exist; fix the path or "
                           f"remove the frame")
    return path


def _read_png(path: Path, file: Path, field: str, written: str) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    _existing(path, file, field, written)
    try:
        with Image.open(path) as img:
            return np.array(img)
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as err:
        raise DatasetError(f"{where(file, field)}: '{written}' is not a readable image "
                           f"({_first_line(err)}); rewrite it as PNG") from None


#: Pillow modes of a frame image and what they are read as (grey is repeated into RGB).
_IMAGE_MODES = {"RGB": "RGB", "RGBA": "RGBA", "L": "RGB", "1": "RGB", "LA": "RGBA",
                "La": "RGBA", "P": None, "PA": "RGBA"}


def _read_frame_image(path: Path, file: Path, field: str, written: str) -> np.ndarray:
    """(H, W, 3 or 4) uint8: RGB or RGBA as written, grey as RGB, grey + alpha as RGBA, palette
    images as RGB(A); 16-bit, float and other images are refused."""
    from PIL import Image, UnidentifiedImageError

    _existing(path, file, field, written)
    try:
        with Image.open(path) as img:
            mode = img.mode
            if mode not in _IMAGE_MODES:
                raise DatasetError(
                    f"{where(file, field)}: '{written}' is a {mode}-mode image "
                    f"({len(img.getbands())} channel(s)), not 8-bit colour or grey; write "
                    f"8-bit RGBA (or RGB)")
            target = _IMAGE_MODES[mode] or ("RGBA" if "transparency" in img.info else "RGB")
            return np.array(img if mode == target else img.convert(target))
    except DatasetError:
        raise
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as err:
        raise DatasetError(f"{where(file, field)}: '{written}' is not a readable image "
                           f"({_first_line(err)}); rewrite it as PNG") from None


def degenerate_triangles(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Indices of the zero-area triangles: those whose frame
    (:func:`nerf_edu.avatar.deform.triangle_frames`, same test) has no inverse.

    >>> v = np.array([[0., 0, 0], [1, 0, 0], [0, 1, 0], [2, 0, 0]])
    >>> degenerate_triangles(v, np.array([[0, 1, 2], [0, 1, 3], [2, 2, 1]])).tolist()
    [1, 2]
    """
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    e1, e2 = b - a, c - a
    area2 = np.linalg.norm(np.cross(e1, e2), axis=-1)
    scale = np.maximum(np.linalg.norm(e1, axis=-1), np.linalg.norm(e2, axis=-1)) ** 2
    return np.flatnonzero(area2 <= np.finfo(np.float64).eps * 16 * scale)


def _check_triangles(path: Path, vertices: np.ndarray, triangles: np.ndarray, fix: str) -> None:
    bad = degenerate_triangles(vertices, triangles)
    if len(bad):
        k = int(bad[0])
        raise DatasetError(f"{path}: f records: {len(bad)} zero-area (degenerate) triangle(s), "
                           f"e.g. face {k + 1} (vertices {(triangles[k] + 1).tolist()}); {fix}")


def _frame_number(entry: dict, fallback: int) -> int:
    stem = Path(str(entry.get("mesh_path", ""))).stem
    return int(stem) if stem.isdigit() else fallback


#: What every INSTA frame must have, and the optional per-frame files.
_FRAME_KEYS = ("file_path", "transform_matrix", "mesh_path", "exp_path")
_PATH_KEYS = {"file_path": "image", "mesh_path": "mesh", "exp_path": "expression file",
              "depth_path": "depth map", "seg_mask_path": "segmentation mask"}


def _frame_paths(root: Path, entry: dict, file: Path, field: str,
                 allow_outside: bool) -> dict[str, Path]:
    """The frame's files, each refused when it is not a path inside ``root`` (unless
    ``allow_outside``) — checked for every path the frame lists, read or not."""
    from nerf_edu.data.transforms import inside, misspelt

    for key in _FRAME_KEYS:
        if key not in entry:
            near = misspelt(entry, key, known=(*_FRAME_KEYS, *_PATH_KEYS))
            fix = (f"rename '{near}' to '{key}'" if near else
                   "add it (every INSTA frame has file_path, transform_matrix, mesh_path and "
                   "exp_path)")
            raise DatasetError(f"{where(file, f'{field}.{key}')}: missing; {fix}")
    return {key: inside(root, entry[key], file, f"{field}.{key}", allow_outside, what,
                        how="allow_outside=True (load_insta)")
            for key, what in _PATH_KEYS.items() if key in entry}


def _read_expression(path: Path, file: Path, field: str, written: str) -> np.ndarray:
    import warnings

    _existing(path, file, field, written)
    try:
        with warnings.catch_warnings():  # an empty file is reported below, not warned about
            warnings.simplefilter("ignore")
            e = np.loadtxt(path, dtype=np.float64, ndmin=1).reshape(-1)
    except (OSError, ValueError) as err:
        raise DatasetError(f"{where(file, field)}: cannot read '{written}' as numbers "
                           f"({_first_line(err)}); write whitespace-separated "
                           f"coefficients") from None
    return e


def load_insta(
    root: str | os.PathLike,
    split: str = "train",
    *,
    n_expressions: int = N_EXPRESSIONS,
    load_depth: bool = True,
    load_seg: bool = True,
    allow_outside: bool = False,
) -> InstaSplit:
    """Read split ``split`` of the INSTA folder ``root`` (see the module docstring).

    Images must be ``h``×``w``, 8-bit RGBA or RGB (alpha 1), grey or grey + alpha (read as RGB
    / RGBA); each tracked mesh must have the topology of ``canonical.obj`` and no zero-area
    triangle; every expression file of the split the same number of coefficients, at least
    ``n_expressions`` (the first ``n_expressions`` are used), all finite. ``depth_path`` and
    ``seg_mask_path`` are optional. Every path a frame lists must lead inside ``root`` (no
    ``..``, absolute path or symbolic link out of it) unless ``allow_outside``.
    """
    root = Path(root)
    if split not in SPLITS:
        raise ValueError(f"load_insta: 'split' must be one of {SPLITS}, got {split!r}")
    file = root / f"transforms_{split}.json"
    if not file.is_file():
        raise DatasetError(f"{file}: not found; point --data at an INSTA folder "
                           f"(transforms_train.json, transforms_val.json, transforms_test.json "
                           f"and canonical.obj, as `nerf-edu scene make head` writes)")
    try:
        meta = json.loads(file.read_text())
    except json.JSONDecodeError as err:
        raise DatasetError(f"{file}: not valid JSON (line {err.lineno}: {err.msg}); fix the "
                           f"syntax") from None
    if not isinstance(meta, dict):
        raise DatasetError(f"{file}: top level must be an object with camera fields and "
                           f"'frames'; write one")
    intrinsics = _intrinsics(meta, file)
    frames = meta.get("frames")
    if not isinstance(frames, list) or not frames:
        raise DatasetError(f"{where(file, 'frames')}: missing or empty; list the frames")
    for i, entry in enumerate(frames):
        if not isinstance(entry, dict):
            raise DatasetError(f"{where(file, f'frames[{i}]')}: must be an object, got "
                               f"{entry!r:.40}; write one object per frame")
    depth_scale = meta.get("integer_depth_scale", DEPTH_SCALE_MM)
    depth_scale = _number(depth_scale, file, "integer_depth_scale")
    canonical_path = root / "canonical.obj"
    if not canonical_path.is_file():
        raise DatasetError(f"{canonical_path}: not found; write the canonical (neutral) tracked "
                           f"mesh next to the transforms files")
    canonical, triangles = read_obj(canonical_path)
    _check_triangles(canonical_path, canonical, triangles,
                     "remove those faces from canonical.obj and from every tracked mesh")
    paths = [_frame_paths(root, entry, file, f"frames[{i}]", allow_outside)
             for i, entry in enumerate(frames)]

    order = sorted(range(len(frames)), key=lambda i: (_frame_number(frames[i], i), i))
    c2w, images, alpha, verts, exps, depths, segs, ids = [], [], [], [], [], [], [], []
    first_exp = None  # (field, file, count) of the first expression file read
    for i in order:
        entry, path = frames[i], paths[i]
        field = f"frames[{i}]"
        c2w.append(_matrix(entry["transform_matrix"], file, f"{field}.transform_matrix"))
        img = _read_frame_image(path["file_path"], file, f"{field}.file_path",
                                entry["file_path"])
        if img.shape[:2] != (intrinsics.h, intrinsics.w):
            raise DatasetError(f"{where(file, f'{field}.file_path')}: '{entry['file_path']}' is "
                               f"{img.shape[1]}x{img.shape[0]} but w x h is {intrinsics.w}x"
                               f"{intrinsics.h}; resize the image or fix w/h")
        rgba = img.astype(np.float32) / 255.0
        images.append(rgba[..., :3])
        alpha.append(rgba[..., 3] if img.shape[2] == 4 else np.ones(img.shape[:2], np.float32))
        mesh = _existing(path["mesh_path"], file, f"{field}.mesh_path", entry["mesh_path"])
        v, t = read_obj(mesh)
        if v.shape != canonical.shape or t.shape != triangles.shape or not np.array_equal(
                t, triangles):
            raise DatasetError(f"{where(file, f'{field}.mesh_path')}: '{entry['mesh_path']}' has "
                               f"{len(v)} vertices / {len(t)} triangles, canonical.obj has "
                               f"{len(canonical)} / {len(triangles)} (or other faces): "
                               f"tracked meshes must share the canonical topology; write it "
                               f"with canonical.obj's vertices and faces")
        _check_triangles(mesh, v, t, f"re-track this frame or remove it from {file.name} "
                                     f"({field})")
        verts.append(v)
        e = _read_expression(path["exp_path"], file, f"{field}.exp_path", entry["exp_path"])
        bad = np.flatnonzero(~np.isfinite(e))
        if len(bad):
            raise DatasetError(f"{where(file, f'{field}.exp_path')}: '{entry['exp_path']}': "
                               f"coefficient {bad[0] + 1} is {e[bad[0]]}; write finite numbers")
        if len(e) < n_expressions:
            raise DatasetError(f"{where(file, f'{field}.exp_path')}: '{entry['exp_path']}' has "
                               f"{len(e)} finite coefficients, {n_expressions} are needed; "
                               f"write at least {n_expressions} (INSTA uses the first "
                               f"{n_expressions})")
        if first_exp is None:
            first_exp = (field, entry["exp_path"], len(e))
        elif len(e) != first_exp[2]:
            raise DatasetError(f"{where(file, f'{field}.exp_path')}: '{entry['exp_path']}' has "
                               f"{len(e)} coefficients but {first_exp[0]} ('{first_exp[1]}') "
                               f"has {first_exp[2]}; write the same number for every frame")
        exps.append(e[:n_expressions])
        if load_depth and "depth_path" in entry:
            d = _read_png(path["depth_path"], file, f"{field}.depth_path", entry["depth_path"])
            if d.shape != (intrinsics.h, intrinsics.w) or not np.issubdtype(d.dtype, np.integer):
                raise DatasetError(f"{where(file, f'{field}.depth_path')}: "
                                   f"'{entry['depth_path']}' has shape {d.shape} {d.dtype}; "
                                   f"write a {intrinsics.w}x{intrinsics.h} uint16 PNG")
            depths.append(d.astype(np.float32) * depth_scale)
        if load_seg and "seg_mask_path" in entry:
            s = _read_png(path["seg_mask_path"], file, f"{field}.seg_mask_path",
                          entry["seg_mask_path"])
            if s.shape[:2] != (intrinsics.h, intrinsics.w):
                raise DatasetError(f"{where(file, f'{field}.seg_mask_path')}: "
                                   f"'{entry['seg_mask_path']}' is {s.shape[1]}x{s.shape[0]} "
                                   f"but w x h is {intrinsics.w}x{intrinsics.h}; resize the "
                                   f"mask")
            segs.append((s[..., 0] if s.ndim == 3 else s).astype(np.uint8))
        ids.append(_frame_number(entry, i))
    n = len(order)
    return InstaSplit(
        root=root, split=split, intrinsics=intrinsics, c2w=np.stack(c2w),
        images=np.stack(images), alpha=np.stack(alpha), vertices=np.stack(verts),
        triangles=triangles, canonical=canonical,
        expressions=np.stack(exps).astype(np.float32),
        depth=np.stack(depths) if len(depths) == n else None,
        seg=np.stack(segs) if len(segs) == n else None,
        frame_ids=np.asarray(ids),
    )
