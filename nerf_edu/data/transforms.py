"""Datasets in the ``transforms.json`` format of NeRF, instant-ngp and nerfstudio.

Two forms share one loader:

* **Blender** (NeRF's synthetic scenes): ``camera_angle_x`` (horizontal field of view, radians),
  frames with ``file_path`` *without* extension (``./train/r_0`` → ``train/r_0.png``), RGBA images
  composited on a chosen background, split files ``transforms_{train,val,test}.json``.
* **instant-ngp / nerfstudio** (real captures such as ``fox``): pinhole intrinsics ``fl_x fl_y cx
  cy``, image size ``w h``, OpenCV distortion ``k1 k2 p1 p2`` (undistorted into the rays, see
  :mod:`nerf_edu.data.distortion`), ``aabb_scale``, ``file_path`` *with* extension; nerfstudio
  lets each frame override the camera keys. One file; its ``train_filenames`` /
  ``val_filenames`` / ``test_filenames`` lists (nerfstudio's) make the splits when present,
  else a deterministic holdout.

Camera-to-world matrices are in the OpenGL convention (camera looks down −z, +y up), as both
forms write them. Every problem is a one-line :class:`~nerf_edu.data.errors.DatasetError`
naming the file, the field and the fix; frames whose image is missing are skipped with one
:class:`~nerf_edu.data.errors.DatasetWarning` listing them (or refused with ``strict=True``).

>>> import tempfile, pathlib
>>> from nerf_edu.data.scenes import write_scene
>>> root = write_scene("sphere", pathlib.Path(tempfile.mkdtemp()), size=16, n_train=4, n_val=1,
...                    n_test=1)
>>> data = load_transforms(root)
>>> data.form, tuple(data.train.images.shape), data.test.camera.w
('blender', (4, 16, 16, 3), 16)
"""

from __future__ import annotations

import json
import math
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from nerf_edu.data.distortion import undistort_pixels
from nerf_edu.data.errors import DatasetError, DatasetWarning, where
from nerf_edu.data.validate import (
    camera_to_world,
    check_inside,
    inside,
    misspelt,
    number,
    pixel_size,
    require,
)

__all__ = [
    "BACKGROUNDS",
    "background_colour",
    "Camera",
    "Dataset",
    "ImageSet",
    "holdout_split",
    "load_transforms",
    "read_image",
]

SPLITS = ("train", "val", "test")
#: Named backgrounds for compositing RGBA images: (r, g, b) in [0, 1].
BACKGROUNDS: dict[str, tuple[float, float, float]] = {
    "white": (1.0, 1.0, 1.0),
    "black": (0.0, 0.0, 0.0),
}
#: instant-ngp maps file coordinates p to its unit cube as p·scale + offset (defaults below);
#: the scene box is that cube grown ``aabb_scale`` times about its centre.
NGP_SCALE = 0.33
NGP_OFFSET = (0.5, 0.5, 0.5)
#: The box of NeRF's Blender scenes (objects fit in [-1.5, 1.5]^3; cameras at radius 4).
BLENDER_AABB = ((-1.5, -1.5, -1.5), (1.5, 1.5, 1.5))
_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".PNG", ".JPG", ".JPEG")
#: Pillow modes read as colour: grey, grey + alpha, palette, RGB(A), CMYK / YCbCr (JPEG), and
#: 16-bit grey (scaled by 1/65535). Others (32-bit float "F", ...) have no unambiguous reading.
COLOUR_MODES = ("1", "L", "LA", "La", "P", "PA", "RGB", "RGBA", "RGBa", "RGBX", "CMYK",
                "YCbCr", "I;16", "I;16B", "I;16L", "I")
_MODE_NAMES = {"F": "32-bit float", "HSV": "hue-saturation-value", "LAB": "L*a*b*"}
_CAMERA_KEYS = ("fl_x", "fl_y", "cx", "cy", "w", "h", "k1", "k2", "p1", "p2")


# --------------------------------------------------------------------------------------------
# Cameras and image sets
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Camera:
    """A pinhole camera with OpenCV radial/tangential distortion (all in pixels of *this*
    resolution; distortion coefficients are dimensionless)."""

    fx: float
    fy: float
    cx: float
    cy: float
    w: int
    h: int
    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0

    @property
    def distorted(self) -> bool:
        return any(v != 0.0 for v in (self.k1, self.k2, self.p1, self.p2))

    def resized(self, w: int, h: int) -> Camera:
        """The same camera for an image resampled to ``w`` x ``h`` pixels (focal lengths and
        principal point scale with the image; distortion acts on normalised coordinates and is
        unchanged)."""
        sx, sy = w / self.w, h / self.h
        return replace(
            self, fx=self.fx * sx, fy=self.fy * sy, cx=self.cx * sx, cy=self.cy * sy, w=w, h=h
        )

    def intrinsics(self):
        """The :class:`nerf_edu.render.Intrinsics` of the pinhole part."""
        from nerf_edu.render import Intrinsics

        return Intrinsics(self.fx, self.fy, self.cx, self.cy, self.w, self.h)

    def pixel_centres(self) -> torch.Tensor:
        """(h, w, 2) float64 (u, v) of the pixel centres (+0.5), undistorted when the camera
        has distortion, i.e. where the pinhole camera would have seen each pixel's light."""
        v, u = torch.meshgrid(
            torch.arange(self.h, dtype=torch.float64) + 0.5,
            torch.arange(self.w, dtype=torch.float64) + 0.5,
            indexing="ij",
        )
        pixels = torch.stack([u, v], dim=-1)
        if self.distorted:
            pixels = undistort_pixels(
                pixels, self.fx, self.fy, self.cx, self.cy, self.k1, self.k2, self.p1, self.p2
            )
        return pixels


@dataclass
class ImageSet:
    """The images of one split and their cameras.

    images: (N, H, W, 3) float32 in [0, 1], composited on the dataset's background;
    alphas: (N, H, W) float32 or None when the images have no alpha channel;
    c2w: (N, 4, 4) float32 camera-to-world (OpenGL convention); cameras: N cameras;
    files: N image paths; indices: N positions of the frames in their transforms file.
    """

    split: str
    images: torch.Tensor
    alphas: torch.Tensor | None
    c2w: torch.Tensor
    cameras: list[Camera]
    files: list[Path]
    indices: list[int]

    def __len__(self) -> int:
        return int(self.images.shape[0])

    @property
    def camera(self) -> Camera:
        """The camera of the first frame (all frames of a set share w and h)."""
        return self.cameras[0]

    def rays(self, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Origins and unit directions (H, W, 3) of every pixel of image ``i``, float32,
        distortion included."""
        from nerf_edu.render import pixel_rays

        cam = self.cameras[i]
        c2w = self.c2w[i].to(torch.float64)
        if cam.distorted:  # undistorted pixel-centre coordinates already include the +0.5
            origins, directions = pixel_rays(cam.intrinsics(), c2w, cam.pixel_centres(), center=0.0)
        else:
            origins, directions = pixel_rays(cam.intrinsics(), c2w)
        return origins.to(torch.float32), directions.to(torch.float32)

    def all_rays(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Origins, directions and target colours of every pixel of every image, flattened to
        (N·H·W, 3) each: what the trainer samples batches from."""
        origins, directions = zip(*(self.rays(i) for i in range(len(self))), strict=True)
        flat = lambda xs: torch.stack(xs).reshape(-1, 3)  # noqa: E731
        return flat(origins), flat(directions), self.images.reshape(-1, 3)


@dataclass
class Dataset:
    """A scene: its splits, the box that holds it and the background its images use.

    aabb: (2, 3) float32 [min, max] corner of the scene box in world coordinates;
    background: (3,) RGB the RGBA images were composited on; form: 'blender' or 'ngp';
    missing: frames listed whose images are absent (skipped); aabb_scale: how many times the
    box is grown about instant-ngp's unit cube (the file's ``aabb_scale``; 1 for the Blender
    form), which sets the occupancy grid's cascades.
    """

    root: Path
    form: str
    splits: dict[str, ImageSet]
    aabb: torch.Tensor
    background: torch.Tensor
    missing: list[str] = field(default_factory=list)
    aabb_scale: float = 1.0

    @property
    def train(self) -> ImageSet:
        return self.splits["train"]

    @property
    def val(self) -> ImageSet:
        return self.splits["val"]

    @property
    def test(self) -> ImageSet:
        return self.splits["test"]

    def summary(self) -> str:
        cam = self.train.camera
        counts = ", ".join(f"{k} {len(v)}" for k, v in self.splits.items())
        return (
            f"{self.root} ({self.form} form): {counts} images of {cam.w}x{cam.h} px, "
            f"box {self.aabb[0].tolist()} .. {self.aabb[1].tolist()}"
            + (f", {len(self.missing)} frames without images skipped" if self.missing else "")
        )


# --------------------------------------------------------------------------------------------
# Field readers: each check raises one line naming file, field and fix
# --------------------------------------------------------------------------------------------


def _read_json(path: Path) -> dict:
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise DatasetError(
            f"{path}: file not found; point --data at a folder with transforms.json"
        ) from None
    except OSError as err:
        raise DatasetError(f"{path}: cannot read ({err.strerror}); check permissions") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as err:
        raise DatasetError(
            f"{path}: not valid JSON (line {err.lineno} column {err.colno}: {err.msg}); "
            "fix the file"
        ) from None
    if not isinstance(data, dict):
        raise DatasetError(f"{path}: top level is a {type(data).__name__}, expected an object; "
                           "write an object with the camera keys and 'frames'")
    frames = require(data, "frames", path)
    if not isinstance(frames, list) or not frames:
        raise DatasetError(
            f"{path}: frames: expected a non-empty list of frames, got {frames!r:.40}; "
            "write a list with one object per image"
        )
    return data


# --------------------------------------------------------------------------------------------
# Images
# --------------------------------------------------------------------------------------------


def read_image(path: Path, field_name: str = "file_path") -> np.ndarray:
    """An image file as float32 (H, W, C) in [0, 1] with C = 3 (RGB) or 4 (RGBA).

    8- and 16-bit PNG/JPEG through Pillow; grey images become RGB, grey + alpha RGBA,
    palette images RGB or RGBA. Unreadable or truncated files, and images with no colour
    reading (e.g. 32-bit float ones), raise :class:`DatasetError` naming the file.
    """
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as img:
            img.load()
            mode = img.mode
            if mode not in COLOUR_MODES:
                raise DatasetError(
                    f"{path}: image mode {mode} ({len(img.getbands())} channel(s), "
                    f"{_MODE_NAMES.get(mode, 'not a colour image')}) has no RGB reading; "
                    f"write it as an 8- or 16-bit RGB, RGBA or grey PNG ({field_name})"
                )
            if mode in ("I;16", "I;16B", "I;16L", "I"):
                arr = np.asarray(img, dtype=np.float32) / 65535.0
                arr = np.repeat(arr[..., None], 3, axis=-1)
                return arr
            if mode not in ("RGB", "RGBA"):
                img = img.convert("RGBA" if "A" in mode or "transparency" in img.info else "RGB")
            arr = np.asarray(img, dtype=np.float32) / 255.0
    except DatasetError:
        raise
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as err:
        raise DatasetError(
            f"{path}: cannot read image ({type(err).__name__}: {str(err)[:80]}); "
            f"replace the file or remove its frame ({field_name})"
        ) from None
    return arr


def _resize(arr: np.ndarray, w: int, h: int) -> np.ndarray:
    """Area-average resample of (H, W, C) float32 to (h, w, C) (Pillow's BOX filter per channel)."""
    from PIL import Image

    if arr.shape[1] == w and arr.shape[0] == h:
        return arr
    chans = [
        np.asarray(Image.fromarray(arr[..., c]).resize((w, h), Image.Resampling.BOX))
        for c in range(arr.shape[-1])
    ]
    return np.stack(chans, axis=-1).astype(np.float32)


def _resolve_image(root: Path, file_path: str, form: str, file, name: str, allow_outside: bool):
    """The image path of a frame (or None when absent); refuses paths outside ``root``."""
    path = inside(root, file_path, file, name, allow_outside)
    for candidate in [path] + [path.with_name(path.name + s) for s in _IMAGE_SUFFIXES]:
        if candidate.is_file():  # Blender form: file_path has no extension
            check_inside(root, candidate, file_path, file, name, allow_outside)  # a link?
            return candidate.resolve()
    return None


# --------------------------------------------------------------------------------------------
# Loader
# --------------------------------------------------------------------------------------------


@dataclass
class _Frame:
    index: int
    image: Path
    c2w: np.ndarray
    camera: dict  # raw camera keys (form-specific), resolved once the image size is known


def _frame_camera_keys(data: dict, frame: dict) -> dict:
    """Top-level camera keys, overridden per frame where nerfstudio allows it."""
    keys = {k: data[k] for k in _CAMERA_KEYS if k in data}
    keys.update({k: frame[k] for k in _CAMERA_KEYS if k in frame})
    keys["_per_frame"] = {k for k in _CAMERA_KEYS if k in frame}  # to name the field in errors
    for k in ("camera_angle_x", "camera_angle_y"):
        if k in data:
            keys[k] = data[k]
    return keys


def _parse_frames(path: Path, data: dict, root: Path, form: str, allow_outside: bool):
    frames, missing = [], []
    for i, frame in enumerate(data["frames"]):
        prefix = f"frames[{i}]."
        if not isinstance(frame, dict):
            raise DatasetError(f"{path}: frames[{i}]: expected an object, got {frame!r:.40}")
        file_path = require(frame, "file_path", path, prefix)
        c2w = camera_to_world(require(frame, "transform_matrix", path, prefix), path,
                      prefix + "transform_matrix")
        image = _resolve_image(root, file_path, form, path, prefix + "file_path", allow_outside)
        if image is None:
            missing.append(file_path)
            continue
        frames.append(_Frame(i, image, c2w, _frame_camera_keys(data, frame)))
    return frames, missing


def _camera(
    keys: dict, form: str, image_w: int, image_h: int, file, prefix: str, image: Path | None = None
) -> Camera:
    """The camera of one frame at its file's resolution; checks the image size."""
    per_frame = keys.get("_per_frame", set())

    def name(k: str) -> str:  # a per-frame override is named with its frame, else top level
        return prefix + k if k in per_frame else k

    if form == "ngp":
        if "fl_x" not in keys:
            raise DatasetError(f"{where(file, prefix + 'fl_x')}: missing key; add 'fl_x' to the "
                               "frame or at the top level")
        w = pixel_size(keys["w"], file, name("w")) if "w" in keys else image_w
        h = pixel_size(keys["h"], file, name("h")) if "h" in keys else image_h
        fx = number(keys["fl_x"], file, name("fl_x"), positive=True)
        fy = number(keys.get("fl_y", fx), file, name("fl_y"), positive=True)
        cx = number(keys.get("cx", w / 2), file, name("cx"))
        cy = number(keys.get("cy", h / 2), file, name("cy"))
        dist = {k: number(keys.get(k, 0.0), file, name(k)) for k in ("k1", "k2", "p1", "p2")}
        cam = Camera(fx, fy, cx, cy, w, h, **dist)
    else:
        angle = number(keys["camera_angle_x"], file, "camera_angle_x", positive=True)
        if angle >= math.pi:
            raise DatasetError(
                f"{where(file, 'camera_angle_x')}: {angle} rad is not a field of view below pi; "
                "write the horizontal field of view in radians"
            )
        fx = 0.5 * image_w / math.tan(0.5 * angle)
        if "camera_angle_y" in keys:
            angle_y = number(keys["camera_angle_y"], file, "camera_angle_y", positive=True)
            fy = 0.5 * image_h / math.tan(0.5 * angle_y)
        else:
            fy = fx
        cam = Camera(fx, fy, image_w / 2, image_h / 2, image_w, image_h)
    if (image_w, image_h) != (cam.w, cam.h):
        raise DatasetError(
            f"{where(file, name('w') + '/h')}: {image or 'image'} is {image_w}x{image_h} px but "
            f"{name('w')}/h say "
            f"{cam.w}x{cam.h}; resize the image or correct w and h"
        )
    return cam


def background_colour(background) -> np.ndarray:
    """The (3,) float32 colour of a ``background`` option: ``"white"``, ``"black"`` or an
    (r, g, b) triple in [0, 1]; a ValueError names the option and the choices otherwise."""
    if isinstance(background, str):
        if background not in BACKGROUNDS:
            raise ValueError(
                f"background: unknown name '{background}'; use one of {', '.join(BACKGROUNDS)} "
                "or an (r, g, b) triple in [0, 1]"
            )
        return np.array(BACKGROUNDS[background], dtype=np.float32)
    bg = np.asarray(background, dtype=np.float32).reshape(-1)
    if bg.shape != (3,) or not np.all((bg >= 0) & (bg <= 1)):
        raise ValueError(f"background: expected an (r, g, b) triple in [0, 1], got {background!r}")
    return bg


def _load_images(
    split: str, frames: list[_Frame], form: str, file, downscale: float, background: np.ndarray
) -> ImageSet:
    images, alphas, cameras = [], [], []
    size = None
    for fr in frames:
        arr = read_image(fr.image, f"frames[{fr.index}].file_path in {file}")
        h, w = arr.shape[:2]
        cam = _camera(fr.camera, form, w, h, file, f"frames[{fr.index}].", fr.image)
        if size is None:
            size = (w, h)
        elif (w, h) != size:
            raise DatasetError(
                f"{fr.image}: image is {w}x{h} px, other images of split '{split}' are "
                f"{size[0]}x{size[1]}; resize it (all images of a split share one size)"
            )
        new_w, new_h = max(1, int(w // downscale)), max(1, int(h // downscale))
        arr = _resize(arr, new_w, new_h)
        if arr.shape[-1] == 4:
            alpha = arr[..., 3:]
            alphas.append(alpha[..., 0])
            arr = arr[..., :3] * alpha + background * (1 - alpha)
        images.append(arr[..., :3])
        cameras.append(cam.resized(new_w, new_h))
    if alphas and len(alphas) != len(images):
        alphas = []  # mixed RGB/RGBA: alpha is not known for every image
    return ImageSet(
        split=split,
        images=torch.from_numpy(np.stack(images)).float(),
        alphas=torch.from_numpy(np.stack(alphas)).float() if alphas else None,
        c2w=torch.from_numpy(np.stack([fr.c2w for fr in frames])).float(),
        cameras=cameras,
        files=[fr.image for fr in frames],
        indices=[fr.index for fr in frames],
    )


def holdout_split(n: int, every: int = 8) -> dict[str, list[int]]:
    """Deterministic splits of ``n`` frames for a capture without split files: frame ``i`` goes
    to test when ``i % every == 0``, to val when ``i % every == every // 2``, else to train
    (LLFF's every-8th holdout, plus a disjoint validation set for choosing settings). With too
    few frames for that (``n <= every // 2``) the last frame is the validation view.

    >>> holdout_split(10, every=4)
    {'train': [1, 3, 5, 7, 9], 'val': [2, 6], 'test': [0, 4, 8]}
    >>> holdout_split(4)
    {'train': [1, 2], 'val': [3], 'test': [0]}
    """
    if every < 3:
        raise ValueError(f"holdout_split: every must be >= 3, got {every}")
    if n < 3:
        raise ValueError(f"holdout_split: need at least 3 frames, got {n}")
    test = [i for i in range(n) if i % every == 0]
    val = [i for i in range(n) if i % every == every // 2] or [n - 1]
    held = set(test) | set(val)
    return {"train": [i for i in range(n) if i not in held], "val": val, "test": test}


#: nerfstudio's held-out views in one transforms.json: top-level lists of file paths.
SPLIT_LISTS = {s: f"{s}_filenames" for s in SPLITS}


def _listed_split(data: dict, path: Path, root: Path, frames: list[_Frame],
                  lost: list[str]) -> dict[str, list[int]] | None:
    """The splits that ``train_filenames``, ``val_filenames`` and ``test_filenames`` name (as
    nerfstudio writes them: file paths relative to the dataset folder), as positions in
    ``frames``; None when the file has none of these lists (the holdout split then applies).
    A frame in no list is left out; with only one of the val and test lists, both splits are
    that list; a listed frame whose image is missing is skipped (it is in ``lost``)."""
    listed = {s: data[k] for s, k in SPLIT_LISTS.items() if k in data}
    if not listed:
        return None
    if "train" not in listed or len(listed) < 2:
        given = ", ".join(SPLIT_LISTS[s] for s in listed)
        raise DatasetError(f"{path}: {given}: held-out views are listed without "
                           f"{'train_filenames' if 'train' not in listed else 'val_filenames'}; "
                           "list train_filenames and val_filenames or test_filenames (or "
                           "remove the lists to hold out every 8th frame)")
    for s, names in listed.items():
        if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
            raise DatasetError(f"{where(path, SPLIT_LISTS[s])}: expected a list of file paths, "
                               f"got {names!r:.40}; write e.g. [\"images/0001.jpg\"]")

    def key(name: str) -> Path:
        return (root / name).resolve()

    position = {}
    for i, fr in enumerate(frames):  # Blender form: file paths written without extension
        position.setdefault(fr.image, i)
        position.setdefault(fr.image.with_suffix(""), i)
    absent = {key(name) for name in lost}
    splits: dict[str, list[int]] = {}
    for s, names in listed.items():
        idx = []
        for j, name in enumerate(names):
            k = key(name)
            if k in position:
                idx.append(position[k])
            elif k not in absent:
                raise DatasetError(f"{where(path, f'{SPLIT_LISTS[s]}[{j}]')}: '{name}' is no "
                                   "frame's file_path; list the file_path of a frame (relative "
                                   "to the dataset folder) or remove the entry")
        if not idx:
            raise DatasetError(f"{where(path, SPLIT_LISTS[s])}: no frame listed there has an "
                               "image; list at least one frame whose image exists")
        splits[s] = list(dict.fromkeys(idx))
    splits.setdefault("val", splits.get("test"))
    splits.setdefault("test", splits.get("val"))
    trained = set(splits["train"])
    for s in ("val", "test"):
        both = [frames[i].image.name for i in splits[s] if i in trained]
        if both:
            raise DatasetError(f"{where(path, SPLIT_LISTS[s])}: {len(both)} frame(s) also in "
                               f"train_filenames (e.g. {both[0]}); a held-out view must not be "
                               "trained on: remove them from one of the lists")
    return {s: splits[s] for s in SPLITS}


def _form(data: dict, path: Path) -> str:
    if "fl_x" in data or any(isinstance(f, dict) and "fl_x" in f for f in data["frames"]):
        return "ngp"
    if "camera_angle_x" in data:
        return "blender"
    known = (*_CAMERA_KEYS, "camera_angle_y", "aabb_scale", "scale", "offset", "frames")
    for key in ("camera_angle_x", "fl_x"):
        near = misspelt(data, key, known)
        if near is not None:
            raise DatasetError(f"{where(path, key)}: missing key, but '{near}' is present; "
                               f"rename '{near}' to '{key}'")
    raise DatasetError(
        f"{path}: no camera intrinsics (neither 'camera_angle_x' nor 'fl_x'); add "
        "'camera_angle_x' (Blender form) or 'fl_x', 'fl_y', 'cx', 'cy', 'w', 'h' (instant-ngp form)"
    )


def _aabb_scale(data: dict, form: str, path: Path) -> float:
    if form == "blender" and "aabb_scale" not in data:
        return 1.0
    return number(data.get("aabb_scale", 1), path, "aabb_scale", positive=True)


def _aabb(data: dict, form: str, path: Path) -> np.ndarray:
    if form == "blender" and "aabb_scale" not in data:
        return np.array(BLENDER_AABB, dtype=np.float32)
    aabb_scale = number(data.get("aabb_scale", 1), path, "aabb_scale", positive=True)
    scale = number(data.get("scale", NGP_SCALE), path, "scale", positive=True)
    offset = data.get("offset", list(NGP_OFFSET))
    if not isinstance(offset, list) or len(offset) != 3:
        raise DatasetError(f"{path}: offset: expected a list of 3 numbers, got {offset!r:.40}; "
                           "write [x, y, z]")
    offset = np.array([number(o, path, "offset") for o in offset])
    # ngp's cube [0.5 - a/2, 0.5 + a/2]^3 mapped back to file coordinates: (q - offset) / scale
    lo = (0.5 - aabb_scale / 2 - offset) / scale
    hi = (0.5 + aabb_scale / 2 - offset) / scale
    return np.stack([lo, hi]).astype(np.float32)


def load_transforms(
    root: str | Path,
    *,
    downscale: float = 1.0,
    background: str | tuple[float, float, float] = "white",
    strict: bool = False,
    holdout_every: int = 8,
    allow_outside: bool = False,
) -> Dataset:
    """Load a transforms.json dataset (Blender or instant-ngp/nerfstudio form) from ``root``.

    root: a folder with ``transforms_{train,val,test}.json`` (used when present) or
    ``transforms.json`` (split by its ``train_filenames`` / ``val_filenames`` /
    ``test_filenames`` lists when it has them, else by :func:`holdout_split`), or the path of a
    transforms file.
    downscale: integer-like factor ≥ 1; images are area-averaged and intrinsics scaled.
    background: 'white', 'black' or (r, g, b) for compositing RGBA images.
    strict: make frames whose image is missing an error instead of one warning.
    allow_outside: read images whose file_path points outside ``root`` (refused by default).
    """
    root = Path(root)
    if root.is_file():
        root, files = root.parent, {None: root}
    elif not root.is_dir():
        raise DatasetError(f"{root}: no such folder; point --data at a dataset folder")
    else:
        split_files = {s: root / f"transforms_{s}.json" for s in SPLITS}
        if all(p.is_file() for p in split_files.values()):
            files = split_files
        elif (root / "transforms.json").is_file():
            files = {None: root / "transforms.json"}
        else:
            raise DatasetError(
                f"{root}: neither transforms.json nor transforms_{{train,val,test}}.json found; "
                "point --data at a transforms.json dataset (or write one: nerf-edu scene make)"
            )
    if isinstance(downscale, bool) or not isinstance(downscale, (int, float)) or not (
        math.isfinite(downscale) and downscale >= 1
    ):
        raise ValueError(f"downscale: must be a number >= 1, got {downscale!r}")
    bg = background_colour(background)

    parsed, forms, missing, first = {}, {}, [], None
    for split, path in files.items():
        data = _read_json(path)
        first = first or (data, path)
        form = _form(data, path)
        forms.setdefault(form, path)
        frames, lost = _parse_frames(path, data, root, form, allow_outside)
        missing += [f"{path.name}:{m}" if split else m for m in lost]
        parsed[split] = (path, form, frames, lost)
    if len(forms) > 1:
        (form_a, path_a), (form_b, path_b) = forms.items()
        raise DatasetError(
            f"{path_b}: instant-ngp form (fl_x) but {path_a.name} is in the Blender form "
            "(camera_angle_x); use one form in all split files"
            if form_b == "ngp" else
            f"{path_b}: Blender form (camera_angle_x) but {path_a.name} is in the instant-ngp "
            "form (fl_x); use one form in all split files"
        )
    form = next(iter(forms))

    if missing and strict:
        raise DatasetError(
            f"{root}: {len(missing)} frame(s) listed have no image file: {', '.join(missing)}; "
            "add the images, or remove those frames (or drop --strict to skip them)"
        )

    def absent(lost: list[str]) -> str:
        return f" ({len(lost)} listed without image file: {', '.join(lost)})" if lost else ""

    if None in parsed:
        path, form, frames, lost = parsed[None]
        if len(frames) < 3:
            raise DatasetError(
                f"{path}: frames: only {len(frames)} frame(s) with images{absent(lost)}; need "
                "at least 3 to hold out validation and test views: add images"
            )
        groups = _listed_split(first[0], path, root, frames, lost)
        if groups is None:
            groups = holdout_split(len(frames), holdout_every)
        chosen = {s: (path, [frames[i] for i in idx]) for s, idx in groups.items()}
    else:
        chosen = {s: (path, frames) for s, (path, _, frames, _) in parsed.items()}
        for path, _, frames, lost in parsed.values():
            if not frames:
                raise DatasetError(f"{path}: frames: no frame has an image{absent(lost)}; add "
                                   "the images")

    splits = {
        s: _load_images(s, frames, form, path, downscale, bg)
        for s, (path, frames) in chosen.items()
    }
    if missing:  # warned only once the rest loaded: a failing load prints its error alone
        warnings.warn(
            f"{root}: {len(missing)} frame(s) listed have no image file: {', '.join(missing)}; "
            "skipping them (use strict=True / --strict to make this an error)",
            DatasetWarning,
            stacklevel=2,
        )
    return Dataset(
        root=root,
        form=form,
        splits=splits,
        aabb=torch.from_numpy(_aabb(first[0], form, first[1])),
        background=torch.from_numpy(bg),
        missing=missing,
        aabb_scale=_aabb_scale(first[0], form, first[1]),
    )
