"""The frames of a video file or of a folder of images, read one at a time.

A talking-head capture arrives either as a video file (anything FFmpeg decodes: mp4, mov, mkv,
webm, avi, …; read through OpenCV, which bundles FFmpeg) or as a folder of frames (png, jpg,
bmp, tif or webp, ordered by the numbers in their names). :func:`open_frames` checks what it
can at once — the file exists and decodes, the folder holds images of one size, there are
enough frames — and every problem is one :class:`TrackError` that names the file (and the
frame) and the fix. Iterating gives ``(index, rgb)`` with ``rgb`` an (H, W, 3) uint8 array;
the frames are decoded again on every pass, so a long 1080p video never sits in memory.
"""

from __future__ import annotations

import os
import re
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nerf_edu.data.errors import DatasetError

__all__ = ["IMAGE_SUFFIXES", "FrameSource", "TrackError", "open_frames"]

#: Image files a folder of frames may hold.
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")


class TrackError(DatasetError):
    """Input the tracker cannot use; the one-line message names the file, the frame and the
    fix (a :class:`~nerf_edu.data.DatasetError`, so the command line prints it as one)."""


def _natural_key(path: Path) -> tuple:
    return tuple(int(t) if t.isdigit() else t for t in re.split(r"(\d+)", path.name))


@dataclass
class FrameSource:
    """The frames of ``path`` (a video file or a folder of images): ``width`` × ``height``
    pixels, ``fps`` (None for a folder), ``n_frames`` (what the video's header announces or
    how many images the folder holds). Iterate for ``(index, rgb)``."""

    path: Path
    width: int
    height: int
    n_frames: int
    fps: float | None
    files: list[Path] | None = None

    def __len__(self) -> int:
        return self.n_frames

    @property
    def is_video(self) -> bool:
        return self.files is None

    def frame_name(self, index: int) -> str:
        """How a message names frame ``index``: the image file, or ``video frame N``."""
        if self.files is not None:
            return str(self.files[index])
        return f"{self.path}: frame {index}"

    def __iter__(self) -> Iterator[tuple[int, np.ndarray]]:
        if self.files is not None:
            for i, f in enumerate(self.files):
                yield i, _read_image(f, (self.height, self.width))
            return
        import cv2

        cap = cv2.VideoCapture(str(self.path))
        try:
            index = 0
            while True:
                ok, bgr = cap.read()
                if not ok:
                    break
                yield index, np.ascontiguousarray(bgr[..., ::-1])
                index += 1
        finally:
            cap.release()
        if index < self.n_frames - 1:  # headers round; a shortfall of one frame is normal
            warnings.warn(f"{self.path}: the video ends after {index} frames, its header "
                          f"announces {self.n_frames}; the frames after {index - 1} are not "
                          f"used (re-encode it with ffmpeg if that is wrong)", stacklevel=2)
            self.n_frames = index


def _read_image(path: Path, shape: tuple[int, int] | None = None) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as img:
            rgb = np.asarray(img.convert("RGB"))
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as err:
        raise TrackError(f"{path}: not a readable image ({str(err).splitlines()[0][:80]}); "
                         f"re-export the frame or remove it from the folder") from None
    if shape is not None and rgb.shape[:2] != shape:
        raise TrackError(f"{path}: {rgb.shape[1]}x{rgb.shape[0]} px, the first frame is "
                         f"{shape[1]}x{shape[0]}; give frames of one size")
    return rgb


def open_frames(path: str | os.PathLike, *, min_frames: int = 10) -> FrameSource:
    """Open the video file or frame folder ``path`` (see the module docstring); at least
    ``min_frames`` frames are needed."""
    path = Path(path)
    if path.is_dir():
        files = sorted((p for p in path.iterdir()
                        if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()), key=_natural_key)
        if len(files) < min_frames:
            raise TrackError(f"{path}: {len(files)} image files ({', '.join(IMAGE_SUFFIXES)}), "
                             f"the tracker needs at least {min_frames} frames; give a longer "
                             f"sequence")
        h, w = _read_image(files[0]).shape[:2]
        return FrameSource(path, w, h, len(files), None, files)
    if not path.is_file():
        raise TrackError(f"{path}: not found; give a video file or a folder of frames")
    import cv2

    cap = cv2.VideoCapture(str(path))
    try:
        ok, first = cap.read() if cap.isOpened() else (False, None)
        if not ok or first is None:
            raise TrackError(f"{path}: cannot decode a frame of it (not a video FFmpeg reads, "
                             f"or damaged); re-encode it (ffmpeg -i IN -c:v libx264 OUT.mp4) or "
                             f"give a folder of frames")
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0) or None
    finally:
        cap.release()
    if n <= 0:  # no count in the header: count by decoding
        cap = cv2.VideoCapture(str(path))
        while cap.grab():
            n += 1
        cap.release()
    if n < min_frames:
        raise TrackError(f"{path}: {n} frames, the tracker needs at least {min_frames}; give a "
                         f"longer video")
    return FrameSource(path, int(first.shape[1]), int(first.shape[0]), n, fps)
