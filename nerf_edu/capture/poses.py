"""Camera poses for a reader's own photos or video: structure from motion with COLMAP
(through pycolmap), written as a ``transforms.json`` that ``nerf-edu train --data DIR`` reads.

The stages (``nerf-edu poses IMAGES_OR_VIDEO --out DIR``), each with its progress bar and time:

1. **frames** — the photos copied into ``DIR/images`` (or the sharpest frame of each of
   ``frames`` equal time windows of a video; :mod:`nerf_edu.capture.frames`);
2. **features** — SIFT keypoints and descriptors of every image (CPU), on the image shrunk so
   its long side is at most ``max_image_size`` (keypoints are scaled back to full size);
3. **matching** — descriptors matched between pairs of images, each pair verified by a
   RANSAC fit of its two-view geometry. Every pair (*exhaustive*) up to 100 photos or 40 video
   frames, beyond that *sequential* (frames in time order, photos in name order): each image
   with its 10 successors and those 2^k further on, plus every pair of about 30 evenly spaced
   key images, which closes the loop of a walk around an object (100 frames: 1491 pairs
   instead of 4950);
4. **mapping** — COLMAP's incremental mapper: a well-matched pair first, then one image at a
   time registered against the points seen so far, points triangulated, bundle adjustment
   (one camera shared by all images: focal lengths and distortion refined with the poses).
   The largest model is kept. It must agree with the strongest pairs' epipolar geometry
   (:func:`pair_consistency`) and hold 90 % of the images; if not, mapping runs again with
   the next seed (up to three times). The model is then bundle-adjusted once more with its
   principal point free, as colmap2nerf does (:func:`_refine`);
5. **writing** — the poses turned into instant-ngp's convention and frame, and written.

COLMAP's world has no up, no centre and no scale. As instant-ngp's ``colmap2nerf.py`` does,
the file's world (:func:`normalising_transform`) turns the mean camera up vector to +z, puts
the origin where the cameras' optical axes pass closest (the least-squares point of the axes;
the median of the sparse points when the axes do not converge, e.g. a forward-facing capture)
and scales so that the cameras lie on average 4 units from it, like NeRF's synthetic scenes;
the loader's default ``scale`` 0.33 and ``offset`` 0.5 then put [-1.5, 1.5]^3 around the
object into instant-ngp's unit cube. ``aabb_scale`` (:func:`choose_aabb_scale`) grows that
cube by the smallest power of two that holds 90 % of the sparse points and every camera.

Held-out views are written out, as nerfstudio does (``train_filenames``, ``val_filenames``,
``test_filenames``; the loader honours them): :func:`nerf_edu.data.holdout_split` of the
registered frames in name order. The images COLMAP could not register are listed under
``unregistered``; the ``colmap`` block holds the counts, the mean reprojection error and the
similarity from COLMAP's world to the file's, so ``colmap/sparse/0`` (COLMAP's own model) and
``sparse_points.ply`` (the points in the file's world) can be drawn with the cameras.

:func:`align_poses` and :func:`rotation_errors_deg` compare estimated poses with known ones
(the synthetic capture's, or a shipped transforms.json) up to the similarity that structure
from motion cannot know.

pycolmap (the ``capture`` extra) is imported only when poses are estimated.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import tempfile
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from nerf_edu.capture.frames import (
    PosesError,
    Shot,
    copy_photos,
    extract_video_frames,
    list_photos,
    other_files,
)
from nerf_edu.data.errors import DatasetWarning

__all__ = [
    "CAMERA_MODELS",
    "MATCHERS",
    "PosesError",
    "PosesResult",
    "align_poses",
    "apply_similarity",
    "choose_aabb_scale",
    "estimate_poses",
    "image_pairs",
    "normalising_transform",
    "read_ply_points",
    "rotation_errors_deg",
]

#: COLMAP camera models the loader can read, and how their parameters map onto
#: fl_x fl_y cx cy k1 k2 p1 p2 (missing ones are 0, a single focal length is both).
CAMERA_MODELS = {
    "OPENCV": ("fl_x", "fl_y", "cx", "cy", "k1", "k2", "p1", "p2"),
    "PINHOLE": ("fl_x", "fl_y", "cx", "cy"),
    "SIMPLE_PINHOLE": ("f", "cx", "cy"),
    "SIMPLE_RADIAL": ("f", "cx", "cy", "k1"),
    "RADIAL": ("f", "cx", "cy", "k1", "k2"),
}
MATCHERS = ("auto", "exhaustive", "sequential")
#: Up to this many photos (video frames) ``auto`` matches every pair; beyond, sequentially.
EXHAUSTIVE_MAX = 100
EXHAUSTIVE_MAX_VIDEO = 40
#: Cameras end up this far from the scene's centre on average (NeRF's synthetic scenes).
CAMERA_DISTANCE = 4.0
#: Pairs with at least this many verified matches must agree with the reconstruction
#: (:func:`pair_consistency`); with more than MAX_INCONSISTENT of them disagreeing, or fewer
#: than REGISTERED_GOAL of the images registered, mapping is run again with the next seed, up
#: to MAPPING_ATTEMPTS times, and the best model kept (:func:`_map_checked`).
STRONG_PAIR = 100
MAX_INCONSISTENT = 0.10
REGISTERED_GOAL = 0.9
MAPPING_ATTEMPTS = 3
#: The principal point is refined only when that lowers the reprojection error this much.
REFINE_GAIN = 0.002
#: Sparse points further out than this share of them may lie outside the scene box.
BOX_QUANTILE = 0.9
NGP_SCALE = 0.33  # the loader's default scale (nerf_edu.data.transforms.NGP_SCALE)
INSTALL_HINT = 'pip install -e ".[capture]"'


# --------------------------------------------------------------------------------------------
# Geometry: similarities, the file's frame, comparison with known poses
# --------------------------------------------------------------------------------------------


def _similarity(scale: float, rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = scale * np.asarray(rotation, dtype=np.float64)
    m[:3, 3] = translation
    return m


def apply_similarity(transform: np.ndarray, c2w: np.ndarray) -> np.ndarray:
    """Camera-to-world matrices (N, 4, 4) moved by the similarity ``transform`` (4, 4: s·R | t):
    centres c -> s R c + t, orientations R_c -> R R_c (kept orthonormal)."""
    transform = np.asarray(transform, dtype=np.float64)
    scale = np.cbrt(np.linalg.det(transform[:3, :3]))
    rot = transform[:3, :3] / scale
    out = np.array(c2w, dtype=np.float64, copy=True)
    out[:, :3, :3] = rot @ out[:, :3, :3]
    out[:, :3, 3] = out[:, :3, 3] @ transform[:3, :3].T + transform[:3, 3]
    return out


def align_poses(c2w_est: np.ndarray, c2w_ref: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """The similarity (scale s, rotation R, translation t) that best maps the estimated camera
    centres onto the reference ones, ``ref ≈ s R est + t`` in least squares (Umeyama 1991: the
    SVD of the centres' cross-covariance, a reflection ruled out). Structure from motion knows
    poses only up to such a similarity, so estimated and true poses are compared after it.

    >>> rng = np.random.default_rng(0)
    >>> est = np.tile(np.eye(4), (5, 1, 1)); est[:, :3, 3] = rng.normal(size=(5, 3))
    >>> ref = apply_similarity(_similarity(2.0, np.eye(3)[[1, 0, 2]] * [1, -1, 1], [1, 2, 3]), est)
    >>> s, R, t = align_poses(est, ref)
    >>> round(s, 6), np.round(t, 6).tolist()
    (2.0, [1.0, 2.0, 3.0])
    """
    x = np.asarray(c2w_est, dtype=np.float64)[:, :3, 3]
    y = np.asarray(c2w_ref, dtype=np.float64)[:, :3, 3]
    if len(x) != len(y) or len(x) < 3:
        raise ValueError(f"align_poses: need the same number (>= 3) of estimated and reference "
                         f"poses, got {len(x)} and {len(y)}")
    mx, my = x.mean(axis=0), y.mean(axis=0)
    xc, yc = x - mx, y - my
    var_x = float((xc**2).sum(axis=1).mean())
    if var_x <= 0:
        raise ValueError("align_poses: the estimated camera centres coincide; no similarity")
    u, d, vt = np.linalg.svd(yc.T @ xc / len(x))
    signs = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        signs[2] = -1.0
    rot = u @ np.diag(signs) @ vt
    scale = float((d * signs).sum() / var_x)
    return scale, rot, my - scale * rot @ mx


def rotation_errors_deg(c2w_est: np.ndarray, c2w_ref: np.ndarray,
                        rotation: np.ndarray | None = None) -> np.ndarray:
    """(N,) angles in degrees between each reference camera orientation and the estimated one
    turned by ``rotation`` (the R of :func:`align_poses`; identity when None): the angle of
    R_ref^T R R_est (as atan2 of its sine and cosine, exact for small angles too)."""
    r_est = np.asarray(c2w_est, dtype=np.float64)[:, :3, :3]
    r_ref = np.asarray(c2w_ref, dtype=np.float64)[:, :3, :3]
    if rotation is not None:
        r_est = np.asarray(rotation, dtype=np.float64) @ r_est
    rel = np.einsum("nji,njk->nik", r_ref, r_est)
    cos = (np.trace(rel, axis1=1, axis2=2) - 1.0) / 2.0
    axis = np.stack([rel[:, 2, 1] - rel[:, 1, 2], rel[:, 0, 2] - rel[:, 2, 0],
                     rel[:, 1, 0] - rel[:, 0, 1]], axis=1)
    sin = 0.5 * np.linalg.norm(axis, axis=1)
    return np.degrees(np.arctan2(sin, cos))


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit direction a to unit direction b (Rodrigues)."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    v, c = np.cross(a, b), float(a @ b)
    if c < -1 + 1e-12:  # opposite: half a turn about any axis perpendicular to a
        axis = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(axis) < 1e-6:
            axis = np.cross(a, [0.0, 1.0, 0.0])
        axis /= np.linalg.norm(axis)
        return 2.0 * np.outer(axis, axis) - np.eye(3)
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + k + k @ k / (1.0 + c)


def axes_centre(origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, bool]:
    """The point closest (in least squares) to the lines ``origins + t directions``: the
    solution of sum_i (I - d_i d_i^T) (p - o_i) = 0. ``ok`` is False when the lines do not
    converge on a point in front of the cameras (nearly parallel axes, or the point behind most
    of them), so another centre must be used."""
    d = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    proj = np.eye(3)[None] - d[:, :, None] * d[:, None, :]
    a = proj.sum(axis=0)
    b = np.einsum("nij,nj->i", proj, origins)
    eig = np.linalg.eigvalsh(a / len(d))
    if eig[0] < 1e-3:  # the axes span less than ~2 degrees: no point where they meet
        return origins.mean(axis=0), False
    p = np.linalg.solve(a, b)
    in_front = np.einsum("ni,ni->n", p - origins, d) > 0
    return p, bool(in_front.mean() > 0.5)


def normalising_transform(c2w: np.ndarray, points: np.ndarray | None = None
                          ) -> tuple[np.ndarray, str]:
    """The similarity (4, 4) from COLMAP's world (camera-to-world matrices ``c2w`` in the OpenGL
    convention, sparse ``points`` (P, 3)) to the file's world, and how the centre was found
    ("optical axes" or "sparse points"); see the module docstring. Its rotation turns the mean
    camera up (+y) to +z; its scale puts the cameras 4 units from the centre on average."""
    c2w = np.asarray(c2w, dtype=np.float64)
    up = c2w[:, :3, 1].mean(axis=0)
    if np.linalg.norm(up) < 1e-9:
        up = np.array([0.0, 0.0, 1.0])
    rot = _rotation_between(up, np.array([0.0, 0.0, 1.0]))
    origins = c2w[:, :3, 3] @ rot.T
    looking = -c2w[:, :3, 2] @ rot.T  # OpenGL cameras look down -z
    centre, ok = axes_centre(origins, looking)
    method = "optical axes"
    if not ok:
        if points is not None and len(points):
            centre, method = np.median(np.asarray(points) @ rot.T, axis=0), "sparse points"
        else:
            method = "camera centres"
    dist = float(np.linalg.norm(origins - centre, axis=1).mean())
    scale = CAMERA_DISTANCE / dist if dist > 0 else 1.0
    return _similarity(scale, rot, -scale * centre), method


def choose_aabb_scale(c2w: np.ndarray, points: np.ndarray | None,
                      quantile: float = BOX_QUANTILE) -> int:
    """instant-ngp's ``aabb_scale`` for a scene in the file's frame: the smallest power of two
    (1 .. 128) whose box, [-1.5, 1.5]^3 (the unit cube under the default scale 0.33) grown that
    many times, holds every camera and ``quantile`` of the sparse points (by their largest
    coordinate; the far background's last points and outliers may lie outside)."""
    reach = float(np.abs(np.asarray(c2w)[:, :3, 3]).max())
    if points is not None and len(points):
        reach = max(reach, float(np.quantile(np.abs(points).max(axis=1), quantile)))
    half = 0.5 / NGP_SCALE  # half-width of the unit cube in file units
    a = 1
    while a < 128 and a * half < reach:
        a *= 2
    return a


# --------------------------------------------------------------------------------------------
# Pairs to match
# --------------------------------------------------------------------------------------------


def image_pairs(n: int, method: str, overlap: int = 10, key_images: int = 30
                ) -> list[tuple[int, int]]:
    """The pairs (i < j) of ``n`` images to match: every pair (``"exhaustive"``), or
    ``"sequential"``: each image with its ``overlap`` successors and those 2^k further on, plus
    every pair of about ``key_images`` evenly spaced key images (loop closure).

    >>> image_pairs(4, "exhaustive")
    [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
    >>> len(image_pairs(200, "sequential")) < len(image_pairs(200, "exhaustive")) // 4
    True
    """
    if method == "exhaustive":
        return [(i, j) for i in range(n) for j in range(i + 1, n)]
    if method != "sequential":
        raise ValueError(f"matcher: unknown method {method!r}; use exhaustive or sequential")
    pairs = set()
    for i in range(n):
        for j in range(i + 1, min(n, i + overlap + 1)):
            pairs.add((i, j))
        step = 1
        while step <= overlap:
            step *= 2
        while i + step < n:
            pairs.add((i, i + step))
            step *= 2
    keys = sorted({round(k) for k in np.linspace(0, n - 1, min(n, key_images))})
    pairs.update((a, b) for ia, a in enumerate(keys) for b in keys[ia + 1:])
    return sorted(pairs)


# --------------------------------------------------------------------------------------------
# The result
# --------------------------------------------------------------------------------------------


@dataclass
class PosesResult:
    """What ``nerf-edu poses`` wrote and measured: ``root`` (the dataset folder), the image
    counts, the names of the unregistered images, the mean reprojection error (pixels), the
    number of sparse points, the seconds of each stage, the camera (transforms.json keys), the
    chosen ``aabb_scale``, the matcher used and how the centre was found."""

    root: Path
    n_images: int
    registered: list[str]
    unregistered: list[str]
    reprojection_error: float
    n_points: int
    seconds: dict[str, float]
    camera: dict[str, float]
    aabb_scale: int
    matcher: str
    centre: str
    splits: dict[str, list[str]] = field(default_factory=dict)
    check: dict = field(default_factory=dict)

    @property
    def n_registered(self) -> int:
        return len(self.registered)

    def summary(self) -> str:
        stages = ", ".join(f"{k} {v:.1f} s" for k, v in self.seconds.items())
        cam = self.camera
        return "\n".join([
            f"{self.root}: {self.n_registered} of {self.n_images} images registered "
            f"({100 * self.n_registered / max(1, self.n_images):.0f} %), mean reprojection error "
            f"{self.reprojection_error:.2f} px, {self.n_points} sparse points",
            f"camera: {cam['w']}x{cam['h']} px, fl_x {cam['fl_x']:.1f} fl_y {cam['fl_y']:.1f} "
            f"cx {cam['cx']:.1f} cy {cam['cy']:.1f} px, k1 {cam['k1']:.4f} k2 {cam['k2']:.4f} "
            f"p1 {cam['p1']:.4f} p2 {cam['p2']:.4f}; aabb_scale {self.aabb_scale}, centre from "
            f"the {self.centre}, {self.matcher} matching",
            f"held out: {len(self.splits.get('val', []))} validation and "
            f"{len(self.splits.get('test', []))} test views; "
            f"{100 * self.check.get('inconsistent', 0):.0f} % of "
            f"{self.check.get('pairs', 0)} strongly matched pairs contradict the poses "
            f"({self.check.get('attempts', 1)} mapping run(s)); seconds: {stages} "
            f"(total {sum(self.seconds.values()):.1f} s)",
        ])


# --------------------------------------------------------------------------------------------
# Checks before anything is written
# --------------------------------------------------------------------------------------------


def _import_pycolmap():
    try:
        import pycolmap
    except ImportError:
        raise PosesError(f"pycolmap (COLMAP's Python bindings) is not installed; "
                         f"{INSTALL_HINT} (or pip install pycolmap==4.2.1)") from None
    return pycolmap


def _check_out(out: Path, source: Path) -> None:
    if source.is_dir():
        src, dst = source.resolve(), out.resolve()
        if dst == src or src in dst.parents:
            raise PosesError(f"--out: '{out}' is the input folder {source} or inside it; pass a "
                             "folder outside it (the dataset gets its own copy of the images)")
    if out.exists() and not out.is_dir():
        raise PosesError(f"--out: '{out}' is a file; pass a new or empty folder for the dataset")
    if out.is_dir():
        entries = sorted(p.name for p in out.iterdir())
        held = [n for n in ("transforms.json", "images") if n in entries]
        if held:
            raise PosesError(f"--out: '{out}' already holds a dataset ({' and '.join(held)}); "
                             "pass a new or empty folder (nothing was changed)")
        if entries:
            raise PosesError(f"--out: '{out}' is not empty ({len(entries)} entries, e.g. "
                             f"{entries[0]}); pass a new or empty folder (nothing was changed)")


def _check_options(frames, max_image_size, max_features, matcher, camera_model, min_images,
                   min_registered) -> None:
    for name, value, low in (("frames", frames, 1), ("max_image_size", max_image_size, 64),
                             ("max_features", max_features, 64), ("min_images", min_images, 3)):
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ValueError(f"{name}: must be a whole number >= {low}, got {value!r}")
    if matcher not in MATCHERS:
        raise ValueError(f"matcher: unknown '{matcher}'; use one of {', '.join(MATCHERS)}")
    if camera_model not in CAMERA_MODELS:
        raise ValueError(f"camera_model: unknown '{camera_model}'; use one of "
                         f"{', '.join(CAMERA_MODELS)}")
    if not (isinstance(min_registered, (int, float)) and 0 <= min_registered <= 1):
        raise ValueError(f"min_registered: must be a fraction in 0..1, got {min_registered!r}")


# --------------------------------------------------------------------------------------------
# The stages
# --------------------------------------------------------------------------------------------


@contextlib.contextmanager
def _colmap_log(pycolmap, verbose: bool, folder: Path):
    """COLMAP's log (many lines per image) written to ``folder`` instead of the system's
    temporary folder (the dataset keeps it as ``colmap/log``), or also to the terminal when
    ``verbose``; failures come back as exceptions or as the checks of this module."""
    folder.mkdir(parents=True, exist_ok=True)
    levels = list(pycolmap.logging.Level.__members__.values())
    saved = pycolmap.logging.alsologtostderr, pycolmap.logging.stderrthreshold
    for level in levels:
        pycolmap.logging.set_log_destination(level, str(folder / f"{level.name}."))
    pycolmap.logging.alsologtostderr = verbose
    pycolmap.logging.stderrthreshold = 0 if verbose else 3  # FATAL only on the terminal
    try:
        yield
    finally:
        pycolmap.logging.alsologtostderr, pycolmap.logging.stderrthreshold = saved
        for level in levels:  # close the files (no more log files from this process)
            pycolmap.logging.set_log_destination(level, "")


def _colmap_call(stage: str, func, *args, **kwargs):
    """A pycolmap call whose C++ check failures become one-line :class:`PosesError`s."""
    try:
        return func(*args, **kwargs)
    except (ValueError, RuntimeError) as err:
        first = (str(err).strip().splitlines() or [type(err).__name__])[-1][:160]
        raise PosesError(f"COLMAP failed during {stage} ({first}); rerun with --verbose to "
                         "see its log") from None


def _chunks(items: list, size: int) -> list[list]:
    return [items[i:i + size] for i in range(0, len(items), size)]


def _extract(pycolmap, db: Path, images: Path, names: list[str], camera_model: str,
             max_image_size: int, max_features: int, bar) -> None:
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = camera_model
    _colmap_call("feature extraction", pycolmap.import_images, db, images,
                 pycolmap.CameraMode.SINGLE, image_names=names, options=reader)
    options = pycolmap.FeatureExtractionOptions()
    options.max_image_size = max_image_size
    options.sift.max_num_features = max_features
    # Images already in the database keep their (one, shared) camera; a few images per call
    # keep every core busy and let the bar move.
    per_call = 2 * max(1, os.cpu_count() or 1)
    for chunk in _chunks(names, per_call):
        _colmap_call("feature extraction", pycolmap.extract_features, db, images,
                     image_names=chunk, camera_mode=pycolmap.CameraMode.SINGLE,
                     reader_options=reader, extraction_options=options,
                     device=pycolmap.Device.cpu)
        bar(len(chunk))


def _match(pycolmap, db: Path, work: Path, names: list[str], method: str, seed: int,
           bar) -> tuple[int, int]:
    """Match the pairs of ``method``; returns (pairs tried, pairs geometrically verified)."""
    pairs = image_pairs(len(names), method)
    matching = pycolmap.FeatureMatchingOptions()
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = seed
    per_call = max(50, math.ceil(len(pairs) / 40))
    for k, chunk in enumerate(_chunks(pairs, per_call)):
        listing = work / f"pairs_{k:03d}.txt"
        listing.write_text("".join(f"{names[i]} {names[j]}\n" for i, j in chunk))
        pairing = pycolmap.ImportedPairingOptions()
        pairing.match_list_path = str(listing)
        _colmap_call("matching", pycolmap.match_image_pairs, db, matching_options=matching,
                     pairing_options=pairing, verification_options=verification,
                     device=pycolmap.Device.cpu)
        listing.unlink()
        bar(len(chunk))
    with pycolmap.Database.open(db) as database:
        _, inliers = database.read_two_view_geometry_num_inliers()
    return len(pairs), int(sum(1 for n in inliers if n >= verification.min_num_inliers))


def _map(pycolmap, db: Path, images: Path, sparse: Path, seed: int, bar):
    options = pycolmap.IncrementalPipelineOptions()
    options.min_model_size = 3
    options.random_seed = seed
    options.mapper.random_seed = seed
    options.triangulation.random_seed = seed
    sparse.mkdir(parents=True, exist_ok=True)
    models = _colmap_call(
        "mapping", pycolmap.incremental_mapping, db, images, sparse, options=options,
        initial_image_pair_callback=lambda: bar(2), next_image_callback=lambda: bar(1))
    if not models:
        return None
    return max(models.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()))


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def pair_consistency(pycolmap, db: Path, rec, min_inliers: int = STRONG_PAIR,
                     max_error: float = 4.0) -> tuple[float, int]:
    """How far a reconstruction agrees with the strongest two-view geometries it was built
    from: for every pair of registered images with at least ``min_inliers`` verified matches,
    the median Sampson distance (pixels) of those matches from the epipolar geometry of the
    pair's *reconstructed* relative pose. Returns the share of such pairs whose median is
    above ``max_error`` (the verification's own RANSAC threshold) and the number of pairs.

    Incremental mapping can settle in a wrong solution that its reprojection error does not
    show: on the fox, one run in two or three placed a group of 10 of the 50 cameras metres
    off (their rotations right; their points triangulated a second time, apart from the
    rest's). Such a model contradicts the strong pairs that join the group to the others:
    20 % of its 580 pairs with 100 matches or more are inconsistent, against 3 % in a right
    model (those with 200 or more: 18 % against none). Weak pairs, with tens of matches, are
    often false matches between similar-looking views and are left out."""
    reg = set(rec.reg_image_ids())
    with pycolmap.Database.open(db) as database:
        pair_ids, geometries = database.read_two_view_geometries()
        strong = []
        for pair_id, geometry in zip(pair_ids, geometries, strict=True):
            i1, i2 = pycolmap.pair_id_to_image_pair(pair_id)
            matches = np.asarray(geometry.inlier_matches).reshape(-1, 2)
            if i1 in reg and i2 in reg and len(matches) >= min_inliers:
                strong.append((i1, i2, matches))
        ids = {i for i1, i2, _ in strong for i in (i1, i2)}
        keypoints = {i: database.read_keypoints(i)[:, :2].astype(np.float64) for i in ids}
    rays, w2c = {}, {}
    for i in ids:
        image = rec.images[i]
        rays[i] = np.asarray(rec.cameras[image.camera_id].cam_from_img(keypoints[i]))
        w2c[i] = image.cam_from_world().matrix()
    bad = 0
    for i1, i2, matches in strong:
        r = w2c[i2][:, :3] @ w2c[i1][:, :3].T
        t = w2c[i2][:, 3] - r @ w2c[i1][:, 3]
        if np.linalg.norm(t) < 1e-12:
            continue
        essential = _skew(t / np.linalg.norm(t)) @ r
        squared = pycolmap.compute_squared_sampson_error(rays[i1][matches[:, 0]],
                                                         rays[i2][matches[:, 1]], essential)
        focal = rec.cameras[rec.images[i1].camera_id].mean_focal_length()
        bad += float(np.median(np.sqrt(squared))) * focal > max_error
    return (bad / len(strong) if strong else 0.0), len(strong)


def _refine(pycolmap, rec):
    """A last global bundle adjustment that refines the principal point too, as instant-ngp's
    colmap2nerf runs (``colmap bundle_adjuster --BundleAdjustment.refine_principal_point 1``):
    COLMAP's mapper keeps it at the image centre, and a phone's is often some pixels off (the
    fox's by 15 px, which tilts every camera by 0.6°). Two more parameters always fit a little
    better, so the refinement is kept only when it lowers the mean reprojection error by
    REFINE_GAIN or more (the fox: 0.43 %; a rendered capture, whose principal point is the
    centre: 0.1 % worse) and the point stays within 10 % of the image size of the centre.
    Returns the reconstruction to use and whether the refinement was kept."""
    before = pycolmap.Reconstruction(rec)
    error = rec.compute_mean_reprojection_error()
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_principal_point = True
    options.print_summary = False
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in rec.reg_image_ids():
        config.add_image(image_id)
    config.fix_gauge(pycolmap.BundleAdjustmentGauge.THREE_POINTS)
    adjuster = _colmap_call("the final bundle adjustment",
                            pycolmap.create_default_bundle_adjuster, options, config, rec)
    _colmap_call("the final bundle adjustment", adjuster.solve)
    rec.update_point_3d_errors()
    ok = rec.compute_mean_reprojection_error() <= error * (1.0 - REFINE_GAIN)
    for camera in rec.cameras.values():
        ok &= abs(camera.principal_point_x - camera.width / 2) <= 0.1 * camera.width
        ok &= abs(camera.principal_point_y - camera.height / 2) <= 0.1 * camera.height
        ok &= not camera.has_bogus_params(0.1, 10.0, 1.0)
    return (rec, True) if ok else (before, False)


def _map_checked(pycolmap, db: Path, images: Path, work: Path, n_images: int, seed: int,
                 stage, say):
    """Incremental mapping, run again with the next seed (up to MAPPING_ATTEMPTS times) while
    its model disagrees with its strong pairs (:func:`pair_consistency`) or registers fewer
    than REGISTERED_GOAL of the ``n_images``: which images a run registers depends on its
    seed and, through multi-threading, on the machine's load. The best model is kept (a
    consistent one first, then the most images). Returns it (or None) and the check:
    ``{"inconsistent": share, "pairs": n, "seed": its seed, "attempts": runs}``."""
    best, best_key, check = None, None, {}
    for attempt in range(MAPPING_ATTEMPTS):
        if attempt:
            stage.restart(f"mapping (attempt {attempt + 1})")
        pycolmap.set_random_seed(seed + attempt)
        rec = _map(pycolmap, db, images, work / "models" / str(attempt), seed + attempt, stage)
        check["attempts"] = attempt + 1
        if rec is None:
            say(f"mapping with seed {seed + attempt}: no model; mapping again")
            continue
        share, pairs = pair_consistency(pycolmap, db, rec)
        key = (share <= MAX_INCONSISTENT, rec.num_reg_images(), -share)
        if best_key is None or key > best_key:
            best, best_key = rec, key
            check.update(inconsistent=share, pairs=pairs, seed=seed + attempt)
        if share <= MAX_INCONSISTENT and rec.num_reg_images() >= REGISTERED_GOAL * n_images:
            break
        say(f"mapping with seed {seed + attempt}: {rec.num_reg_images()} of {n_images} images "
            f"registered, {100 * share:.0f} % of the {pairs} strongly matched pairs disagree "
            "with the model; mapping again")
    return best, check


def _camera_keys(camera, model: str) -> dict:
    values = dict(zip(CAMERA_MODELS[model], (float(v) for v in camera.params), strict=True))
    if "f" in values:
        values["fl_x"] = values["fl_y"] = values.pop("f")
    keys = {"fl_x": values["fl_x"], "fl_y": values["fl_y"], "cx": values["cx"],
            "cy": values["cy"], "w": int(camera.width), "h": int(camera.height)}
    keys.update({k: values.get(k, 0.0) for k in ("k1", "k2", "p1", "p2")})
    keys["camera_angle_x"] = 2.0 * math.atan(0.5 * keys["w"] / keys["fl_x"])
    keys["camera_angle_y"] = 2.0 * math.atan(0.5 * keys["h"] / keys["fl_y"])
    return keys


_OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])


def _registered_poses(rec) -> tuple[list[str], np.ndarray]:
    """Names and camera-to-world matrices (OpenGL convention, COLMAP's world) of the registered
    images, in name order. COLMAP stores world-to-camera in OpenCV's convention (x right,
    y down, looking down +z): c2w = inverse(w2c) with its y and z axes flipped."""
    names, mats = [], []
    for image_id in rec.reg_image_ids():
        image = rec.images[image_id]
        w2c = np.eye(4)
        w2c[:3] = image.cam_from_world().matrix()
        names.append(image.name)
        mats.append(np.linalg.inv(w2c) @ _OPENCV_TO_OPENGL)
    order = np.argsort(names, kind="stable")
    return [names[i] for i in order], np.stack([mats[i] for i in order])


def write_ply(path: Path, xyz: np.ndarray, rgb: np.ndarray) -> Path:
    """Points as a binary little-endian PLY (x y z float32, red green blue uint8), the form
    nerfstudio's ``ply_file_path`` points to."""
    xyz = np.asarray(xyz, dtype="<f4").reshape(-1, 3)
    rgb = np.asarray(rgb, dtype=np.uint8).reshape(-1, 3)
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(xyz)}\n"
              "property float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    rows = np.empty(len(xyz), dtype=[("xyz", "<f4", 3), ("rgb", "u1", 3)])
    rows["xyz"], rows["rgb"] = xyz, rgb
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(rows.tobytes())
    return path


def read_ply_points(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """The (P, 3) float32 positions and (P, 3) uint8 colours of a PLY written by
    :func:`write_ply` (``sparse_points.ply``)."""
    data = Path(path).read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    n = int(next(line.split()[2] for line in data[:end].decode("ascii").splitlines()
                 if line.startswith("element vertex")))
    rows = np.frombuffer(data[end:], dtype=[("xyz", "<f4", 3), ("rgb", "u1", 3)], count=n)
    return rows["xyz"].copy(), rows["rgb"].copy()


def _write_dataset(tmp: Path, rec, names_all: list[str], shots: dict[str, Shot], model: str,
                   seconds: dict, matcher: str, pairs: tuple[int, int],
                   refined: bool, check: dict) -> PosesResult:
    from nerf_edu.data.transforms import holdout_split

    names, c2w_colmap = _registered_poses(rec)
    xyz = np.array([p.xyz for p in rec.points3D.values()], dtype=np.float64).reshape(-1, 3)
    rgb = np.array([p.color for p in rec.points3D.values()], dtype=np.uint8).reshape(-1, 3)
    transform, centre = normalising_transform(c2w_colmap, xyz)
    c2w = apply_similarity(transform, c2w_colmap)
    points = xyz @ transform[:3, :3].T + transform[:3, 3]
    aabb_scale = choose_aabb_scale(c2w, points)
    camera = _camera_keys(rec.cameras[rec.images[rec.reg_image_ids()[0]].camera_id], model)
    error = float(rec.compute_mean_reprojection_error())
    file_paths = [f"images/{n}" for n in names]
    split = holdout_split(len(names)) if len(names) >= 3 else {
        "train": list(range(len(names))), "val": [], "test": []}
    splits = {s: [file_paths[i] for i in idx] for s, idx in split.items()}
    unregistered = [n for n in names_all if n not in set(names)]

    frames = []
    for name, path, m in zip(names, file_paths, c2w, strict=True):
        shot = shots[name]
        frame = {"file_path": path, "sharpness": shot.sharpness,
                 "transform_matrix": np.round(m, 10).tolist()}
        if shot.video_frame is not None:
            frame["video_frame"] = shot.video_frame
            if shot.time is not None:
                frame["time"] = round(shot.time, 4)
        frames.append(frame)
    scale = float(np.cbrt(np.linalg.det(transform[:3, :3])))
    doc = {
        "camera_model": "OPENCV",
        **camera,
        "aabb_scale": aabb_scale,
        "ply_file_path": "sparse_points.ply",
        "frames": frames,
        "train_filenames": splits["train"],
        "val_filenames": splits["val"],
        "test_filenames": splits["test"],
        "unregistered": [f"images/{n}" for n in unregistered],
        "colmap": {
            "version": _pycolmap_version(),
            "camera_model": model,
            "images": len(names_all),
            "registered": len(names),
            "points3D": int(len(xyz)),
            "mean_reprojection_error_px": error,
            "matcher": matcher,
            "pairs_matched": pairs[0],
            "pairs_verified": pairs[1],
            "centre": centre,
            "principal_point_refined": refined,
            # pair_consistency: share of the strongly matched pairs the poses contradict
            "pair_check": {**check, "min_inliers": STRONG_PAIR,
                           "max_inconsistent": MAX_INCONSISTENT},
            # x_file = world_from_colmap @ x_colmap (homogeneous): s R x + t
            "world_from_colmap": np.round(transform, 12).tolist(),
            "scale": scale,
            "sparse_model": "colmap/sparse/0",
            "seconds": {k: round(v, 2) for k, v in seconds.items()},
        },
    }
    (tmp / "transforms.json").write_text(json.dumps(doc, indent=2) + "\n")
    write_ply(tmp / "sparse_points.ply", points, rgb)
    model_dir = tmp / "colmap" / "sparse" / "0"
    model_dir.mkdir(parents=True, exist_ok=True)
    rec.write_binary(model_dir)
    result = PosesResult(root=tmp, n_images=len(names_all), registered=names,
                         unregistered=unregistered, reprojection_error=error,
                         n_points=int(len(xyz)), seconds=seconds, camera=camera,
                         aabb_scale=aabb_scale, matcher=matcher, centre=centre, splits=splits,
                         check=check)
    from nerf_edu.capture.plot import plot_cameras

    fig = plot_cameras(c2w, points, rgb, camera, splits=split, title=_plot_title(result))
    fig.savefig(tmp / "cameras.png", dpi=110)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return result


def _plot_title(result: PosesResult) -> str:
    return (f"{result.n_registered} of {result.n_images} images registered, "
            f"{result.reprojection_error:.2f} px mean reprojection error, "
            f"{result.n_points} points")


def _pycolmap_version() -> str:
    import pycolmap

    return str(getattr(pycolmap, "__version__", "?"))


# --------------------------------------------------------------------------------------------
# The command
# --------------------------------------------------------------------------------------------


class _Stage:
    """One stage: a progress bar (shown on a terminal) and its wall-clock seconds."""

    def __init__(self, seconds: dict, name: str, total: int | None, show: bool, unit: str):
        from nerf_edu.instrument import progress

        self.seconds, self.name = seconds, name
        self.bar = progress(total=total, desc=name, unit=unit, disable=not show, leave=True,
                            mininterval=0.5)

    def __enter__(self):
        self.start = time.perf_counter()
        return self

    def __call__(self, n: int = 1) -> None:
        self.bar.update(n)

    def restart(self, desc: str) -> None:
        self.bar.reset()
        self.bar.set_description(desc)

    def __exit__(self, *exc):
        self.seconds[self.name] = time.perf_counter() - self.start
        self.bar.close()


def _registered_error(n_reg: int, n: int, min_registered: float, source: Path,
                      video: bool) -> PosesError:
    more = ("a video that walks slowly around a still object (a fixed camera, or a subject "
            "that moves, gives nothing to triangulate), or more frames (--frames)" if video else
            "more photos taken closer together (each part of the scene in three or more, "
            "about 70 % overlap between neighbours) of a still scene, the camera moving "
            "around the object rather than turning on the spot")
    return PosesError(
        f"{source}: only {n_reg} of {n} images registered ({100 * n_reg / max(1, n):.0f} %, "
        f"below --min-registered {100 * min_registered:.0f} %): the images do not overlap "
        f"enough; give {more}; avoid blur and plain or shiny surfaces (nothing was written)")


def estimate_poses(
    source,
    out: str | os.PathLike,
    *,
    frames: int = 100,
    max_image_size: int = 1600,
    max_features: int = 8192,
    matcher: str = "auto",
    camera_model: str = "OPENCV",
    min_images: int = 3,
    min_registered: float = 0.5,
    seed: int = 0,
    show_progress: bool = True,
    verbose: bool = False,
    log: Callable[[str], None] | None = None,
) -> PosesResult:
    """Estimate the camera poses of the photos in the folder ``source`` (a path), or of
    ``frames`` frames of a video opened by :func:`nerf_edu.track.video.open_frames` (what it
    returns; the capture package stands on no tracker, so the command line opens the video),
    and write the dataset folder ``out``: ``images/``, ``transforms.json``,
    ``sparse_points.ply``, ``cameras.png`` and ``colmap/sparse/0``.

    Everything is written into a temporary folder beside ``out`` that is renamed to ``out`` at
    the end; on any error (a :class:`PosesError`: too few images, images that do not overlap,
    an unreadable video, an ``out`` that is not new or empty or lies inside the photos' folder)
    it is removed and nothing that was on disk has changed. ``max_image_size``: SIFT runs on
    images shrunk to this long side; ``max_features`` per image; ``matcher``: auto, exhaustive
    or sequential; ``camera_model``: one of :data:`CAMERA_MODELS`, shared by all images;
    ``min_registered``: the share of images that must be registered.
    """
    _check_options(frames, max_image_size, max_features, matcher, camera_model, min_images,
                   min_registered)
    say = log or (lambda _msg: None)
    out = Path(out)
    video = None
    if isinstance(source, (str, os.PathLike)):
        source = Path(source)
        if not source.exists():
            raise PosesError(f"{source}: not found; give a folder of photos or a video file")
        if not source.is_dir():
            raise PosesError(f"{source}: a file; pass a folder of photos, or open a video "
                             "with nerf_edu.track.open_frames(path) and pass what it returns "
                             "(as `nerf-edu poses VIDEO` does)")
        files = list_photos(source)
    elif getattr(source, "files", None) is not None:  # open_frames of a folder
        files, source = list(source.files), Path(source.path)
    else:  # an opened video: open_frames of a video file
        video, source = source, Path(source.path)
    _check_out(out, source)
    if video is None and len(files) < min_images:
        raise PosesError(f"{source}: {len(files)} image file(s){other_files(source)}, need "
                         f"at least {min_images} (20 or more, overlapping, for a good "
                         "reconstruction); add photos")
    if video is not None and min(frames, len(video)) < min_images:
        raise PosesError(f"{source}: {len(video)} frame(s) and --frames {frames}: fewer than "
                         f"the {min_images} images needed; give a longer video or more "
                         "--frames")
    pycolmap = _import_pycolmap()

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.poses-", dir=out.parent))
    umask = os.umask(0)
    os.umask(umask)
    tmp.chmod(0o777 & ~umask)  # mkdtemp's is private; the dataset is an ordinary folder
    seconds: dict[str, float] = {}
    try:
        images = tmp / "images"
        images.mkdir()
        work = tmp / "colmap"
        work.mkdir()
        total = len(files) if video is None else len(video)
        with _Stage(seconds, "frames", total, show_progress,
                    "image" if video is None else "frame") as stage:
            if video is None:
                shots = copy_photos(files, images, bar=stage)
            else:
                shots = extract_video_frames(video, frames, images, bar=stage)
        names = [s.name for s in shots]
        if len(names) < min_images:
            raise PosesError(f"{source}: only {len(names)} frames could be read, need at least "
                             f"{min_images}; re-encode the video (ffmpeg -i IN -c:v libx264 "
                             "OUT.mp4)")
        limit = EXHAUSTIVE_MAX if video is None else EXHAUSTIVE_MAX_VIDEO
        method = matcher if matcher != "auto" else (
            "exhaustive" if len(names) <= limit else "sequential")
        say(f"{len(names)} images in {images.relative_to(tmp)}; SIFT at <= {max_image_size} "
            f"px, {method} matching")
        db = work / "database.db"
        pycolmap.set_random_seed(seed)
        with _colmap_log(pycolmap, verbose, work / "log"):
            pycolmap.Database.open(db).close()
            with _Stage(seconds, "features", len(names), show_progress, "image") as stage:
                _extract(pycolmap, db, images, names, camera_model, max_image_size,
                         max_features, stage)
            n_pairs = len(image_pairs(len(names), method))
            with _Stage(seconds, "matching", n_pairs, show_progress, "pair") as stage:
                pairs = _match(pycolmap, db, work, names, method, seed, stage)
            if pairs[1] == 0:
                raise _registered_error(0, len(names), min_registered, source, video is not None)
            with _Stage(seconds, "mapping", len(names), show_progress, "image") as stage:
                rec, check = _map_checked(pycolmap, db, images, work, len(names), seed,
                                          stage, say)
                refined = False
                if rec is not None and rec.num_reg_images() >= 3:
                    rec, refined = _refine(pycolmap, rec)
        n_reg = 0 if rec is None else rec.num_reg_images()
        if n_reg < 3 or n_reg < min_registered * len(names):
            raise _registered_error(n_reg, len(names), min_registered, source, video is not None)
        if check.get("inconsistent", 0.0) > MAX_INCONSISTENT:
            warnings.warn(f"{source}: {100 * check['inconsistent']:.0f} % of the "
                          f"{check['pairs']} strongly matched image pairs contradict the poses "
                          f"after {check['attempts']} mapping runs: some cameras may be "
                          "misplaced; look at cameras.png, try another --seed, or give more "
                          "overlapping images", DatasetWarning, stacklevel=2)
        with _Stage(seconds, "writing", None, show_progress, "file"):
            result = _write_dataset(tmp, rec, names, {s.name: s for s in shots}, camera_model,
                                    seconds, method, pairs, refined, check)
            shutil.rmtree(work / "models", ignore_errors=True)
            db.unlink()
        doc_path = tmp / "transforms.json"  # the writing stage's seconds, now known
        doc = json.loads(doc_path.read_text())
        doc["colmap"]["seconds"] = {k: round(v, 2) for k, v in seconds.items()}
        doc_path.write_text(json.dumps(doc, indent=2) + "\n")
        try:
            os.replace(tmp, out)
        except OSError as err:
            raise PosesError(f"--out: cannot move the finished dataset to '{out}' "
                             f"({err.strerror}); was it created meanwhile? Pass a new or empty "
                             "folder") from None
        result.root = out
        return result
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
