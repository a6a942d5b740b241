"""The images a pose estimate starts from: a reader's photos, or frames picked from a video.

* **A folder of photos** is copied image by image into the dataset's ``images/`` folder (JPEG
  and PNG files byte for byte, so their EXIF focal length reaches COLMAP; other formats as PNG;
  a photo whose EXIF orientation tag says "rotate" is written upright, so that COLMAP and the
  loader, which both read the stored pixels, see what the phone showed). All must share one
  size: one camera.
* **A video** gives ``n`` frames evenly spaced in time: its frames are cut into ``n`` equal
  windows and the sharpest frame of each window is kept (instant-ngp's ``colmap2nerf.py``
  keeps the same measure: the variance of the Laplacian), which avoids the motion-blurred
  frames of a moving phone. The video is decoded once, frame by frame, through
  :func:`nerf_edu.track.video.open_frames`; only the best frame so far of the current window is
  held in memory.

Every frame gets its :func:`sharpness`, which ``transforms.json`` records per frame as
colmap2nerf does.
"""

from __future__ import annotations

import re
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nerf_edu.data.errors import DatasetError

__all__ = ["IMAGE_SUFFIXES", "PosesError", "Shot", "copy_photos", "extract_video_frames",
           "list_photos", "other_files", "sharpness"]

#: Image files a folder of photos may hold (as for :func:`nerf_edu.track.video.open_frames`).
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")


class PosesError(DatasetError):
    """Input that ``nerf-edu poses`` cannot use, or a reconstruction that failed; the one-line
    message names the file (or option) and the fix. Nothing that was already on disk is
    changed when it is raised."""


@dataclass
class Shot:
    """One image of the capture: its file name in ``images/``, its sharpness (variance of the
    Laplacian), where it came from (the source file, or the video frame index and time)."""

    name: str
    sharpness: float
    source: str
    video_frame: int | None = None
    time: float | None = None


def _natural_key(path: Path) -> tuple:
    return tuple(int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", path.name))


def sharpness(rgb: np.ndarray) -> float:
    """The variance of the Laplacian of the grey image (instant-ngp's colmap2nerf
    ``sharpness``: OpenCV's BGR→grey conversion, rounded to 8 bits, then
    ``cv2.Laplacian(grey, cv2.CV_64F).var()``: the 4-neighbour kernel with mirrored borders).
    A blurred image has less high-frequency energy, hence a lower value; only comparisons
    between images of one capture mean anything.

    >>> flat = np.full((8, 8, 3), 100, np.uint8)
    >>> sharpness(flat)
    0.0
    >>> board = (np.indices((8, 8)).sum(axis=0) % 2 * 255).astype(np.uint8)
    >>> sharpness(np.repeat(board[..., None], 3, axis=-1)) > 1000
    True
    """
    rgb = np.ascontiguousarray(rgb)
    try:  # OpenCV (there with the track extra, needed for videos) is ~50x faster
        import cv2
    except ImportError:
        cv2 = None
    if cv2 is not None and rgb.dtype == np.uint8:
        grey = cv2.cvtColor(rgb[..., :3], cv2.COLOR_RGB2GRAY) if rgb.ndim == 3 else rgb
        return float(cv2.Laplacian(grey, cv2.CV_64F).var())
    if rgb.ndim == 3:
        c = rgb[..., :3].astype(np.int64)  # OpenCV's fixed-point luma, rounded
        grey = ((c[..., 0] * 4899 + c[..., 1] * 9617 + c[..., 2] * 1868 + 8192) >> 14)
    else:
        grey = rgb.astype(np.int64)
    g = np.pad(grey.astype(np.float64), 1, mode="reflect")  # = BORDER_REFLECT_101
    lap = g[:-2, 1:-1] + g[2:, 1:-1] + g[1:-1, :-2] + g[1:-1, 2:] - 4.0 * g[1:-1, 1:-1]
    return float(lap.var())


def list_photos(folder: Path) -> list[Path]:
    """The image files of ``folder`` (:data:`IMAGE_SUFFIXES`, those
    :func:`nerf_edu.track.video.open_frames` reads too), in natural order of their names
    (``2.jpg`` before ``10.jpg``)."""
    return sorted((p for p in folder.iterdir()
                   if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()), key=_natural_key)


def other_files(folder: Path) -> str:
    """What else ``folder`` holds, for a message: ``" (and 12 .heic files, which are not
    read; convert them to JPEG)"``, or ``""``."""
    counts: dict[str, int] = {}
    for p in folder.iterdir():
        if p.is_file() and p.suffix.lower() not in IMAGE_SUFFIXES and p.suffix:
            counts[p.suffix.lower()] = counts.get(p.suffix.lower(), 0) + 1
    if not counts:
        return ""
    suffix, n = max(counts.items(), key=lambda kv: kv[1])
    return (f" ({', '.join(IMAGE_SUFFIXES)}; and {n} {suffix} file(s), which are not read: "
            "convert them to JPEG or PNG)")


def _upright(img):
    """The Pillow image turned as its EXIF orientation tag says (None when it needs nothing)."""
    from PIL import ImageOps

    try:
        orientation = img.getexif().get(0x0112, 1)
    except Exception:  # a damaged EXIF block: take the pixels as stored
        return None
    if orientation in (None, 1):
        return None
    return ImageOps.exif_transpose(img)


def copy_photos(files: list[Path], images: Path,
                bar: Callable[[], None] | None = None) -> list[Shot]:
    """Copy the photos ``files`` into the folder ``images`` (see the module docstring); each
    is decoded once (a damaged file is a :class:`PosesError` naming it) for its size and
    sharpness. Returns the shots in the order of ``files``."""
    from PIL import Image, UnidentifiedImageError

    shots, size, first = [], None, None
    used: set[str] = set()
    for path in files:
        try:
            with Image.open(path) as img:
                img.load()
                fmt = img.format
                turned = _upright(img)
                pixels = turned if turned is not None else img
                rgb = np.asarray(pixels.convert("RGB"))
                name = path.name
                keep_bytes = turned is None and fmt in ("JPEG", "PNG") and \
                    path.suffix.lower() in (".jpg", ".jpeg", ".png")
                if not keep_bytes:
                    name = path.stem + (".jpg" if fmt == "JPEG" else ".png")
                if name.lower() in used:  # a.png and a.tif both becoming a.png
                    name = f"{path.stem}_{len(used)}{Path(name).suffix}"
                target = images / name
                if keep_bytes:
                    shutil.copyfile(path, target)
                elif fmt == "JPEG":
                    exif = pixels.getexif()
                    exif.pop(0x0112, None)
                    pixels.convert("RGB").save(target, quality=95, exif=exif.tobytes())
                else:
                    mode = "RGBA" if "A" in pixels.mode or "transparency" in pixels.info \
                        else "RGB"
                    pixels.convert(mode).save(target)
        except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as err:
            raise PosesError(f"{path}: not a readable image ({str(err).splitlines()[0][:80]}); "
                             "re-export it or remove it from the folder") from None
        used.add(name.lower())
        h, w = rgb.shape[:2]
        if size is None:
            size, first = (w, h), path
        elif (w, h) != size:
            raise PosesError(f"{path}: {w}x{h} px, but {first.name} is {size[0]}x{size[1]}; one "
                             "camera means one image size: give photos of one size and "
                             "orientation (resize or drop this one)")
        shots.append(Shot(name=name, sharpness=sharpness(rgb), source=str(path)))
        if bar is not None:
            bar()
    return shots


def extract_video_frames(source, n: int, images: Path, *, quality: int = 95,
                         bar: Callable[[int], None] | None = None) -> list[Shot]:
    """The sharpest frame of each of ``n`` equal time windows of the video ``source`` (a
    :class:`nerf_edu.track.video.FrameSource`), written as ``images/frame_00001.jpg`` ... in
    time order (JPEG of ``quality``). With fewer than ``n`` frames every frame is taken.
    ``bar(k)`` is called with the number of frames decoded since the last call."""
    from PIL import Image

    total = max(1, len(source))
    n = min(n, total)
    shots: list[Shot] = []
    best = None  # (sharpness, index, rgb) of the current window

    def flush():
        score, index, rgb = best
        name = f"frame_{len(shots) + 1:05d}.jpg"
        Image.fromarray(rgb).save(images / name, quality=quality)
        time = index / source.fps if source.fps else None
        shots.append(Shot(name=name, sharpness=score, source=str(source.path),
                          video_frame=index, time=time))

    window = -1
    for index, rgb in source:
        w = min(n - 1, index * n // total)
        if w != window and best is not None:
            flush()
            best = None
        window = w
        score = sharpness(rgb)
        if best is None or score > best[0]:
            best = (score, index, rgb)
        if bar is not None:
            bar(1)
    if best is not None:
        flush()
    return shots
