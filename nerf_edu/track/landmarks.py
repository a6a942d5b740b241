"""Faces and their 478 landmarks in every frame, from mediapipe's bundled models.

mediapipe (Google, Apache-2.0) ships its face detector, its face-mesh model (468 points of a
face mesh plus 10 iris points: 478) and its selfie-segmentation model inside the PyPI wheel, so
nothing is downloaded at run time. Version 0.10.14 is pinned: it is the last one that runs on
NumPy 2 and still carries these "legacy solutions" (0.10.21 needs NumPy < 2, later versions
dropped them).

Two things make it work on any footage, not only on a face that fills a 512² frame:

- **a crop around the face.** The face-mesh model finds faces with a short-range detector and
  reads them at 192² px, so a head 150 px tall in a 1080p frame is missed or read coarsely.
  :meth:`LandmarkDetector.landmarks` therefore runs it on a square crop of twice the face's
  size around where the face is (the previous frame's landmarks, or a detection), resized to
  :data:`CROP_PX`, and maps the points back to the frame.
- **a full-range detector, tiled.** Where the face is not known yet (the first frame, or after
  a frame without a face), :meth:`LandmarkDetector.faces` runs mediapipe's full-range detector
  on the whole frame and, if it finds nothing, on overlapping tiles of it.

:func:`track_landmarks` runs both over a sequence: it keeps one face (the largest at the start,
and then the one nearest to where it was; it says which when there are several), skips frames
without a face with a warning up to a limit, and returns a :class:`LandmarkTrack` in frame
pixels.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from nerf_edu.track.video import TrackError

__all__ = ["CROP_PX", "N_LANDMARKS", "FaceBox", "LandmarkDetector", "LandmarkTrack",
           "import_mediapipe", "track_landmarks"]

#: The side, in pixels, of the crop the face-mesh model reads a face from.
CROP_PX = 384
#: mediapipe's face mesh with iris refinement: 468 mesh points + 2 × 5 iris points.
N_LANDMARKS = 478


def import_mediapipe():
    """mediapipe, imported quietly (its C++ logging off), or a one-line error saying how to
    install it."""
    os.environ.setdefault("GLOG_minloglevel", "2")
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            import mediapipe as mp
    except ImportError as err:
        raise TrackError(f"the tracker needs mediapipe ({err}); install it with `pip install "
                         f"mediapipe==0.10.14` (`make setup` does)") from None
    warnings.filterwarnings("ignore", message=".*SymbolDatabase.GetPrototype.*")
    return mp


@dataclass(frozen=True)
class FaceBox:
    """A face found by the detector: ``x0, y0, x1, y1`` pixels of the frame, ``score``."""

    x0: float
    y0: float
    x1: float
    y1: float
    score: float = 1.0

    @property
    def size(self) -> float:
        return max(self.x1 - self.x0, self.y1 - self.y0)

    @property
    def centre(self) -> np.ndarray:
        return np.array([0.5 * (self.x0 + self.x1), 0.5 * (self.y0 + self.y1)])

    @classmethod
    def of_points(cls, points: np.ndarray) -> FaceBox:
        lo, hi = points.min(0), points.max(0)
        return cls(float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))

    def describe(self) -> str:
        return (f"{self.size:.0f} px face at x {self.x0:.0f}..{self.x1:.0f}, "
                f"y {self.y0:.0f}..{self.y1:.0f}")


def _square_crop(rgb: np.ndarray, centre: np.ndarray, side: float, out: int):
    """The square of ``side`` px around ``centre`` (padded with the border where it leaves the
    frame), resized to ``out`` px, and the map back: frame = origin + crop · scale."""
    import cv2

    half = 0.5 * side
    x0, y0 = centre - half
    scale = side / out
    # an affine warp does crop, pad and resize in one pass
    m = np.array([[1 / scale, 0, -x0 / scale], [0, 1 / scale, -y0 / scale]])
    crop = cv2.warpAffine(rgb, m, (out, out), flags=cv2.INTER_AREA if scale > 1
                          else cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return crop, np.array([x0, y0]), scale


class LandmarkDetector:
    """mediapipe's full-range face detector and its 478-point face mesh (static mode, run on
    crops; see the module docstring). ``min_confidence``: of the detector and the mesh."""

    def __init__(self, min_confidence: float = 0.5) -> None:
        mp = import_mediapipe()
        self._detector = mp.solutions.face_detection.FaceDetection(
            model_selection=1, min_detection_confidence=min_confidence)
        self._mesh = mp.solutions.face_mesh.FaceMesh(
            static_image_mode=True, max_num_faces=2, refine_landmarks=True,
            min_detection_confidence=min_confidence)

    def close(self) -> None:
        self._detector.close()
        self._mesh.close()

    def _detect(self, rgb: np.ndarray, offset=(0.0, 0.0)) -> list[FaceBox]:
        h, w = rgb.shape[:2]
        result = self._detector.process(np.ascontiguousarray(rgb))
        boxes = []
        for det in result.detections or []:
            r = det.location_data.relative_bounding_box
            boxes.append(FaceBox(offset[0] + r.xmin * w, offset[1] + r.ymin * h,
                                 offset[0] + (r.xmin + r.width) * w,
                                 offset[1] + (r.ymin + r.height) * h, float(det.score[0])))
        return boxes

    def faces(self, rgb: np.ndarray) -> list[FaceBox]:
        """Every face in the frame ``rgb`` (H, W, 3) uint8, largest first: the full-range
        detector on the whole frame, then, if it finds none, on overlapping square tiles of
        half the frame's shorter side (a small face is larger in a tile)."""
        boxes = self._detect(rgb)
        if not boxes:
            h, w = rgb.shape[:2]
            side = max(min(h, w) // 2, 64)
            if side < min(h, w):
                step = side // 2
                for y in range(0, max(h - side, 0) + 1, step):
                    for x in range(0, max(w - side, 0) + 1, step):
                        boxes += self._detect(rgb[y: y + side, x: x + side], (x, y))
                boxes = _merge(boxes)
        return sorted(boxes, key=lambda b: -b.size)

    def landmarks(self, rgb: np.ndarray, near: FaceBox) -> np.ndarray | None:
        """The 478 landmarks (478, 2), frame pixels (x right, y down), of the face at ``near``
        — the one whose centre is closest to ``near``'s — or None when the face mesh finds no
        face in the crop around it."""
        crop, origin, scale = _square_crop(rgb, near.centre, 2.0 * max(near.size, 16.0), CROP_PX)
        result = self._mesh.process(crop)
        if not result.multi_face_landmarks:
            return None
        best, best_d = None, np.inf
        for face in result.multi_face_landmarks:
            pts = np.array([[p.x, p.y] for p in face.landmark]) * CROP_PX
            d = np.linalg.norm(pts.mean(0) - 0.5 * CROP_PX)
            if d < best_d:
                best, best_d = pts, d
        return origin + best * scale


def _merge(boxes: list[FaceBox]) -> list[FaceBox]:
    """One box per face from detections on overlapping tiles (the best of those that overlap
    by more than half)."""
    keep: list[FaceBox] = []
    for b in sorted(boxes, key=lambda b: -b.score):
        if all(_overlap(b, k) < 0.5 for k in keep):
            keep.append(b)
    return keep


def _overlap(a: FaceBox, b: FaceBox) -> float:
    w = max(0.0, min(a.x1, b.x1) - max(a.x0, b.x0))
    h = max(0.0, min(a.y1, b.y1) - max(a.y0, b.y0))
    smaller = min((a.x1 - a.x0) * (a.y1 - a.y0), (b.x1 - b.x0) * (b.y1 - b.y0))
    return w * h / max(smaller, 1e-9)


@dataclass
class LandmarkTrack:
    """One face's landmarks over a sequence: ``frames`` (N,) the indices of the frames where
    it was found, ``points`` (N, 478, 2) frame pixels, ``missing`` the frames without it,
    ``width`` × ``height`` the frame size, ``notes`` what the tracker said (several faces,
    frames skipped)."""

    frames: np.ndarray
    points: np.ndarray
    missing: list[int]
    width: int
    height: int
    notes: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.frames)


def track_landmarks(frames: Iterable[tuple[int, np.ndarray]], *, name=str,
                    max_missing: int | float = 0.1, n_frames: int | None = None,
                    detector: LandmarkDetector | None = None, progress=None) -> LandmarkTrack:
    """Landmarks of one face in every frame of ``frames`` (``(index, rgb)`` pairs).

    The face kept is the largest one of the first frame with a face, then, frame after frame,
    the one nearest to where it was. A frame without it is skipped with a warning;
    more than ``max_missing`` such frames (a count, or a fraction of ``n_frames``) is a
    :class:`~nerf_edu.track.video.TrackError` that names the last one. ``name(i)`` says how
    messages name frame ``i``; ``progress`` wraps the iterable (a progress bar).
    """
    own = detector is None
    detector = detector or LandmarkDetector()
    limit = max_missing if isinstance(max_missing, int) else \
        int(max_missing * (n_frames or 0))
    kept, points, missing, notes = [], [], [], []
    box: FaceBox | None = None
    size = (0, 0)
    iterable = progress(frames) if progress is not None else frames
    try:
        for index, rgb in iterable:
            size = rgb.shape[1], rgb.shape[0]
            lm = detector.landmarks(rgb, box) if box is not None else None
            if lm is None:  # lost, or the first frame: look for faces in the whole frame
                faces = detector.faces(rgb)
                if faces:
                    pick = faces[0] if box is None else min(
                        faces, key=lambda f: np.linalg.norm(f.centre - box.centre))
                    if len(faces) > 1:
                        why = "the largest" if box is None else "the one nearest the last seen"
                        notes.append(f"{name(index)}: {len(faces)} faces; keeping {why}, "
                                     f"{pick.describe()}")
                        warnings.warn(notes[-1], stacklevel=2)
                    lm = detector.landmarks(rgb, pick)
            if lm is None:
                missing.append(index)
                if len(missing) > limit:
                    raise TrackError(f"{name(index)}: no face found, the {len(missing)}th frame "
                                     f"without one (at most {limit} may be skipped); check that "
                                     f"the face is visible there, cut those frames out, or "
                                     f"raise --max-missing")
                notes.append(f"{name(index)}: no face found; frame skipped")
                warnings.warn(notes[-1], stacklevel=2)
                box = None if len(kept) == 0 else box
                continue
            kept.append(index)
            points.append(lm)
            box = FaceBox.of_points(lm)
    finally:
        if own:
            detector.close()
    return LandmarkTrack(np.asarray(kept, dtype=np.int64),
                         np.asarray(points, dtype=np.float64).reshape(-1, N_LANDMARKS, 2),
                         missing, size[0], size[1], notes)
