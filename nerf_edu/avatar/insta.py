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

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nerf_edu.data.errors import DatasetError, where
from nerf_edu.data.validate import camera_to_world, inside, misspelt, number, pixel_size, require
from nerf_edu.render.rays import Intrinsics

__all__ = [
    "SPLITS",
    "InstaFrame",
    "InstaFrames",
    "InstaSplit",
    "camera_fields",
    "degenerate_triangles",
    "load_insta",
    "open_insta",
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
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(triangles, dtype=np.int64).reshape(-1, 3) + 1
    # one %-format of the whole array: the same text as np.savetxt, a few times faster
    path.write_text(("v %.7f %.7f %.7f\n" * len(v)) % tuple(v.ravel().tolist())
                    + ("f %d %d %d\n" * len(f)) % tuple(f.ravel().tolist()))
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
    for line_number, line in enumerate(text.splitlines(), start=1):
        if line.startswith("v "):
            verts.append(line[2:])
        elif line.startswith("f "):
            try:
                ids = [int(tok.split("/")[0]) for tok in line[2:].split()]
            except ValueError:
                raise DatasetError(f"{path}: line {line_number}: face '{line.strip()}' is not a "
                                   f"list of vertex indices; write 'f i j k'") from None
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
    expression_header: str = "",
) -> dict:
    """Write one frame's files under ``root`` and return its ``frames[]`` entry (without
    ``transform_matrix``). ``rgba`` (H, W, 4) in [0, 1], ``depth`` (H, W) metres (0 = none),
    ``seg`` (H, W) uint8 labels, ``vertices`` (V, 3) metres, ``expression`` (K,);
    ``expression_header``: a comment line above the coefficients (what they are)."""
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
               fmt="%.8f", header=expression_header)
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


def _intrinsics(meta: dict, file: Path) -> Intrinsics:
    w, h = (pixel_size(require(meta, key, file), file, key) for key in ("w", "h"))

    def focal(axis: str, size: int) -> float | None:
        if f"fl_{axis}" in meta:
            return number(meta[f"fl_{axis}"], file, f"fl_{axis}", positive=True)
        if f"camera_angle_{axis}" in meta:
            angle = number(meta[f"camera_angle_{axis}"], file, f"camera_angle_{axis}",
                           positive=True)
            return 0.5 * size / math.tan(0.5 * angle)
        if f"{axis}_fov" in meta:  # degrees, as instant-ngp spells it
            angle = math.radians(number(meta[f"{axis}_fov"], file, f"{axis}_fov", positive=True))
            return 0.5 * size / math.tan(0.5 * angle)
        return None

    fx, fy = focal("x", w), focal("y", h)
    if fx is None and fy is None:
        raise DatasetError(f"{where(file, 'fl_x')}: no focal length (fl_x/fl_y, camera_angle_x "
                           f"or x_fov); write one")
    fx = fx if fx is not None else fy
    fy = fy if fy is not None else fx
    cx = number(meta.get("cx", 0.5 * w), file, "cx")
    cy = number(meta.get("cy", 0.5 * h), file, "cy")
    return Intrinsics(fx=fx, fy=fy, cx=cx, cy=cy, w=w, h=h)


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


@dataclass
class InstaFrame:
    """One frame of an INSTA split as read from its files: ``image`` (H, W, 3) uint8 straight
    RGB, ``alpha`` (H, W) uint8 (255 for images without alpha), ``vertices`` (V, 3) float32
    tracked mesh (metres), ``expression`` (K,) float32, and, when asked for, ``depth``
    (H, W) float32 metres and ``seg`` (H, W) uint8 labels."""

    image: np.ndarray
    alpha: np.ndarray
    vertices: np.ndarray
    expression: np.ndarray
    depth: np.ndarray | None = None
    seg: np.ndarray | None = None

    @property
    def nbytes(self) -> int:
        return sum(x.nbytes for x in (self.image, self.alpha, self.vertices, self.expression,
                                      self.depth, self.seg) if x is not None)


class InstaFrames:
    """A split of an INSTA folder whose per-frame files are read on first use.

    :func:`open_insta` reads and checks what is small — the transforms file, the camera, every
    frame's ``transform_matrix`` and paths (inside the folder, existing), ``canonical.obj`` —
    so opening costs the same for 40 frames or 2000. :meth:`frame` reads one frame's image,
    mesh and expression (checked as :func:`load_insta` checks them, the same one-line
    :class:`~nerf_edu.data.DatasetError` naming file, field and fix) and keeps it: the images
    as uint8 and the meshes as float32, nothing derived. :meth:`prefetch` reads frames in
    background threads, so that a run validates all of its frames early while it trains;
    :meth:`wait` re-raises the first error a background read met.

    ``c2w`` (N, 4, 4), ``frame_ids`` (N,), ``triangles`` (F, 3), ``canonical`` (V, 3) float64
    and ``intrinsics`` are attributes; frames are in INSTA's order (by ``mesh_path``).
    """

    def __init__(self, root: Path, split: str, intrinsics: Intrinsics,
                 entries: list[tuple[Path, int, dict, dict[str, Path]]], c2w: np.ndarray,
                 canonical: np.ndarray, triangles: np.ndarray, *, n_expressions: int,
                 depth_scale: float, load_depth: bool, load_seg: bool) -> None:
        import threading

        self.root, self.split, self.intrinsics = root, split, intrinsics
        self._entries = entries
        self.c2w, self.canonical, self.triangles = c2w, canonical, triangles
        self.frame_ids = np.asarray([_frame_number(e, i) for _, i, e, _ in entries])
        self.n_expressions, self.depth_scale = n_expressions, depth_scale
        self.load_depth, self.load_seg = load_depth, load_seg
        self._frames: dict[int, InstaFrame] = {}
        self._lock = threading.Lock()
        self._loading: dict[int, threading.Event] = {}
        self._first_exp: tuple[str, str, int] | None = None
        self._pool = None
        self._futures: list = []
        self.read_seconds = 0.0

    def __len__(self) -> int:
        return len(self._entries)

    def __repr__(self) -> str:
        return (f"InstaFrames({self.root}, split={self.split!r}, {len(self)} frames, "
                f"{len(self._frames)} read)")

    @property
    def n_read(self) -> int:
        return len(self._frames)

    @property
    def nbytes(self) -> int:
        """Bytes held by the frames read so far."""
        with self._lock:
            return sum(f.nbytes for f in self._frames.values())

    def frame(self, j: int) -> InstaFrame:
        """Frame ``j`` (0 .. N-1, INSTA's order), read and checked on first use."""
        j = int(j)
        if not 0 <= j < len(self):
            raise IndexError(f"frame {j} out of range for {len(self)} frames")
        while True:
            with self._lock:
                if j in self._frames:
                    return self._frames[j]
                event = self._loading.get(j)
                if event is None:
                    import threading

                    event = self._loading[j] = threading.Event()
                    mine = True
                else:
                    mine = False
            if not mine:  # another thread is reading it: wait, then look again
                event.wait()
                continue
            try:
                import time

                t0 = time.perf_counter()
                frame = self._read(j)
                with self._lock:
                    self._frames[j] = frame
                    self.read_seconds += time.perf_counter() - t0
                return frame
            finally:
                with self._lock:
                    self._loading.pop(j, None)
                event.set()

    def prefetch(self, indices=None, workers: int = 1) -> None:
        """Read ``indices`` (default: all frames) in ``workers`` background threads."""
        from concurrent.futures import ThreadPoolExecutor

        if workers <= 0:
            return
        if self._pool is None:
            self._pool = ThreadPoolExecutor(workers, thread_name_prefix=f"insta-{self.split}")
        order = range(len(self)) if indices is None else indices
        self._futures.extend(self._pool.submit(self.frame, j) for j in order)

    def check(self) -> None:
        """Re-raise the first error a finished background read met (returns at once)."""
        for fut in self._futures:
            if fut.done() and not fut.cancelled() and fut.exception() is not None:
                raise fut.exception()

    def wait(self) -> None:
        """Wait for every background read; re-raise the first error."""
        for fut in self._futures:
            fut.result()

    def close(self) -> None:
        """Stop background reads that have not started (the frames read are kept)."""
        if self._pool is not None:
            for fut in self._futures:
                fut.cancel()
            self._pool.shutdown(wait=True)
            self._pool = None
        self._futures = []

    def subset(self, indices, split: str | None = None,
               canonical: np.ndarray | None = None) -> InstaFrames:
        """Frames ``indices`` of this split (and of nothing else) as a new, unread
        :class:`InstaFrames` (``split`` renames it; ``canonical`` replaces its canonical
        mesh, e.g. by the avatar's when another sequence drives it)."""
        idx = [int(j) for j in indices]
        return InstaFrames(self.root, split or self.split, self.intrinsics,
                           [self._entries[j] for j in idx], self.c2w[idx],
                           self.canonical if canonical is None else canonical, self.triangles,
                           n_expressions=self.n_expressions, depth_scale=self.depth_scale,
                           load_depth=self.load_depth, load_seg=self.load_seg)

    @classmethod
    def concat(cls, parts: list[InstaFrames], split: str) -> InstaFrames:
        """Every frame of ``parts`` (splits of one folder) once, in frame order (a val split
        may repeat test frames)."""
        first = parts[0]
        entries = [e for p in parts for e in p._entries]
        ids = np.concatenate([p.frame_ids for p in parts])
        _, order = np.unique(ids, return_index=True)
        c2w = np.concatenate([p.c2w for p in parts])
        return cls(first.root, split, first.intrinsics, [entries[k] for k in order], c2w[order],
                   first.canonical, first.triangles, n_expressions=first.n_expressions,
                   depth_scale=first.depth_scale, load_depth=first.load_depth,
                   load_seg=first.load_seg)

    def expressions(self, indices) -> np.ndarray:
        """(len(indices), K) float32 expressions of frames ``indices`` (read on use)."""
        return np.stack([self.frame(j).expression for j in indices])

    def _read(self, j: int) -> InstaFrame:
        file, i, entry, path = self._entries[j]
        field, intrinsics = f"frames[{i}]", self.intrinsics
        img = _read_frame_image(path["file_path"], file, f"{field}.file_path",
                                entry["file_path"])
        if img.shape[:2] != (intrinsics.h, intrinsics.w):
            raise DatasetError(f"{where(file, f'{field}.file_path')}: '{entry['file_path']}' is "
                               f"{img.shape[1]}x{img.shape[0]} but w x h is {intrinsics.w}x"
                               f"{intrinsics.h}; resize the image or fix w/h")
        image = np.ascontiguousarray(img[..., :3])
        alpha = (np.ascontiguousarray(img[..., 3]) if img.shape[2] == 4
                 else np.full(img.shape[:2], 255, np.uint8))
        mesh = _existing(path["mesh_path"], file, f"{field}.mesh_path", entry["mesh_path"])
        v, t = read_obj(mesh)
        if v.shape != self.canonical.shape or t.shape != self.triangles.shape or \
                not np.array_equal(t, self.triangles):
            raise DatasetError(f"{where(file, f'{field}.mesh_path')}: '{entry['mesh_path']}' has "
                               f"{len(v)} vertices / {len(t)} triangles, canonical.obj has "
                               f"{len(self.canonical)} / {len(self.triangles)} (or other "
                               f"faces): tracked meshes must share the canonical topology; "
                               f"write it with canonical.obj's vertices and faces")
        _check_triangles(mesh, v, t, f"re-track this frame or remove it from {file.name} "
                                     f"({field})")
        e = _read_expression(path["exp_path"], file, f"{field}.exp_path", entry["exp_path"])
        bad = np.flatnonzero(~np.isfinite(e))
        if len(bad):
            raise DatasetError(f"{where(file, f'{field}.exp_path')}: '{entry['exp_path']}': "
                               f"coefficient {bad[0] + 1} is {e[bad[0]]}; write finite numbers")
        if len(e) < self.n_expressions:
            raise DatasetError(f"{where(file, f'{field}.exp_path')}: '{entry['exp_path']}' has "
                               f"{len(e)} finite coefficients, {self.n_expressions} are needed; "
                               f"write at least {self.n_expressions} (INSTA uses the first "
                               f"{self.n_expressions})")
        with self._lock:
            if self._first_exp is None:
                self._first_exp = (field, entry["exp_path"], len(e))
            first = self._first_exp
        if len(e) != first[2]:
            raise DatasetError(f"{where(file, f'{field}.exp_path')}: '{entry['exp_path']}' has "
                               f"{len(e)} coefficients but {first[0]} ('{first[1]}') "
                               f"has {first[2]}; write the same number for every frame")
        depth = seg = None
        if self.load_depth and "depth_path" in entry:
            d = _read_png(path["depth_path"], file, f"{field}.depth_path", entry["depth_path"])
            if d.shape != (intrinsics.h, intrinsics.w) or not np.issubdtype(d.dtype, np.integer):
                raise DatasetError(f"{where(file, f'{field}.depth_path')}: "
                                   f"'{entry['depth_path']}' has shape {d.shape} {d.dtype}; "
                                   f"write a {intrinsics.w}x{intrinsics.h} uint16 PNG")
            depth = d.astype(np.float32) * self.depth_scale
        if self.load_seg and "seg_mask_path" in entry:
            s = _read_png(path["seg_mask_path"], file, f"{field}.seg_mask_path",
                          entry["seg_mask_path"])
            if s.shape[:2] != (intrinsics.h, intrinsics.w):
                raise DatasetError(f"{where(file, f'{field}.seg_mask_path')}: "
                                   f"'{entry['seg_mask_path']}' is {s.shape[1]}x{s.shape[0]} "
                                   f"but w x h is {intrinsics.w}x{intrinsics.h}; resize the "
                                   f"mask")
            seg = (s[..., 0] if s.ndim == 3 else s).astype(np.uint8)
        return InstaFrame(image, alpha, v.astype(np.float32),
                          e[: self.n_expressions].astype(np.float32), depth, seg)

    def load_all(self) -> InstaSplit:
        """Every frame, read now, stacked into an :class:`InstaSplit` (float images)."""
        frames = [self.frame(j) for j in range(len(self))]
        n = len(frames)
        return InstaSplit(
            root=self.root, split=self.split, intrinsics=self.intrinsics, c2w=self.c2w,
            images=np.stack([f.image for f in frames]).astype(np.float32) / 255.0,
            alpha=np.stack([f.alpha for f in frames]).astype(np.float32) / 255.0,
            vertices=np.stack([f.vertices for f in frames]).astype(np.float64),
            triangles=self.triangles, canonical=self.canonical,
            expressions=np.stack([f.expression for f in frames]),
            depth=(np.stack([f.depth for f in frames])
                   if all(f.depth is not None for f in frames) and n else None),
            seg=(np.stack([f.seg for f in frames])
                 if all(f.seg is not None for f in frames) and n else None),
            frame_ids=self.frame_ids)


def open_insta(
    root: str | os.PathLike,
    split: str = "train",
    *,
    n_expressions: int = N_EXPRESSIONS,
    load_depth: bool = True,
    load_seg: bool = True,
    allow_outside: bool = False,
) -> InstaFrames:
    """Open split ``split`` of the INSTA folder ``root`` for reading frame by frame (see
    :class:`InstaFrames`; what is checked at once and what on each frame's first read)."""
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
    depth_scale = number(depth_scale, file, "integer_depth_scale", positive=True)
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
    c2w = []
    for i in order:  # the small per-frame checks, at once: matrices, files that must exist
        entry, path, field = frames[i], paths[i], f"frames[{i}]"
        c2w.append(camera_to_world(entry["transform_matrix"], file, f"{field}.transform_matrix"))
        for key in _FRAME_KEYS:
            if key != "transform_matrix":
                _existing(path[key], file, f"{field}.{key}", entry[key])
        if load_depth and "depth_path" in entry:
            _existing(path["depth_path"], file, f"{field}.depth_path", entry["depth_path"])
        if load_seg and "seg_mask_path" in entry:
            _existing(path["seg_mask_path"], file, f"{field}.seg_mask_path",
                      entry["seg_mask_path"])
    return InstaFrames(root, split, intrinsics, [(file, i, frames[i], paths[i]) for i in order],
                       np.stack(c2w), canonical, triangles, n_expressions=n_expressions,
                       depth_scale=depth_scale, load_depth=load_depth, load_seg=load_seg)


def load_insta(
    root: str | os.PathLike,
    split: str = "train",
    *,
    n_expressions: int = N_EXPRESSIONS,
    load_depth: bool = True,
    load_seg: bool = True,
    allow_outside: bool = False,
) -> InstaSplit:
    """Read split ``split`` of the INSTA folder ``root`` (see the module docstring), every
    frame now (:func:`open_insta` reads them on use instead).

    Images must be ``h``×``w``, 8-bit RGBA or RGB (alpha 1), grey or grey + alpha (read as RGB
    / RGBA); each tracked mesh must have the topology of ``canonical.obj`` and no zero-area
    triangle; every expression file of the split the same number of coefficients, at least
    ``n_expressions`` (the first ``n_expressions`` are used), all finite. ``depth_path`` and
    ``seg_mask_path`` are optional. Every path a frame lists must lead inside ``root`` (no
    ``..``, absolute path or symbolic link out of it) unless ``allow_outside``.
    """
    return open_insta(root, split, n_expressions=n_expressions, load_depth=load_depth,
                      load_seg=load_seg, allow_outside=allow_outside).load_all()
