r"""One square crop for the whole sequence: a fixed virtual camera around the head.

An avatar trainer wants the head large in the frame and the camera still. Cropping each frame
around its own face would move the camera from frame to frame (and change its principal
point); :func:`steady_crop` instead takes **one** square that holds the head in every frame —
the union of each frame's head box (the face's landmarks, grown upwards for the hair, downwards
for the neck and sideways for the ears) — and resizes it to ``size`` pixels. Cropping and
resizing a pinhole image is again a pinhole image: the focal length scales by
:math:`s = \text{size}/\text{side}` and the principal point moves to
:math:`(\mathbf c - \mathbf o)\,s` (:meth:`Crop.principal_point`), with :math:`\mathbf o` the
crop's corner. Where the square leaves the frame, the frame's border is repeated and the
pixels are marked invalid (the matte is zero there).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["HEAD_MARGINS", "Crop", "head_boxes", "steady_crop"]

#: How far the head reaches beyond the face's landmarks, as fractions of the face's height:
#: up (hair), down (neck), sideways (ears, hair).
HEAD_MARGINS = {"up": 0.55, "down": 0.45, "side": 0.35}


@dataclass(frozen=True)
class Crop:
    """The square ``x0 .. x0 + side``, ``y0 .. y0 + side`` (frame pixels) resized to ``size``²
    output pixels."""

    x0: float
    y0: float
    side: float
    size: int

    @property
    def scale(self) -> float:
        """Output pixels per frame pixel."""
        return self.size / self.side

    def to_output(self, points: np.ndarray) -> np.ndarray:
        """Frame pixel coordinates (..., 2) → output pixel coordinates."""
        return (np.asarray(points) - [self.x0, self.y0]) * self.scale

    def principal_point(self, width: int, height: int) -> np.ndarray:
        """The frame's centre (where the principal point of an uncropped camera lies) in output
        pixels."""
        return self.to_output(np.array([0.5 * width, 0.5 * height]))

    def apply(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(image (size, size, 3) uint8, valid (size, size) bool)``: the crop of the frame
        ``rgb``, area-averaged when shrinking, the frame's border repeated outside it."""
        import cv2

        s = self.scale
        m = np.array([[s, 0, -self.x0 * s], [0, s, -self.y0 * s]])
        flags = cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
        out = cv2.warpAffine(rgb, m, (self.size, self.size), flags=flags,
                             borderMode=cv2.BORDER_REPLICATE)
        h, w = rgb.shape[:2]
        ones = np.full((h, w), 255, np.uint8)
        valid = cv2.warpAffine(ones, m, (self.size, self.size), flags=cv2.INTER_NEAREST,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=0) > 0
        return out, valid


def head_boxes(points: np.ndarray, margins: dict | None = None) -> np.ndarray:
    """(N, 4) ``x0, y0, x1, y1`` of the head in each frame from its face landmarks (N, L, 2):
    the landmarks' box grown by ``margins`` (:data:`HEAD_MARGINS`) of the face's height."""
    m = {**HEAD_MARGINS, **(margins or {})}
    lo, hi = points.min(1), points.max(1)
    h = hi[:, 1] - lo[:, 1]
    return np.stack([lo[:, 0] - m["side"] * h, lo[:, 1] - m["up"] * h,
                     hi[:, 0] + m["side"] * h, hi[:, 1] + m["down"] * h], -1)


def steady_crop(points: np.ndarray, width: int, height: int, size: int, *,
                margin: float = 0.05, margins: dict | None = None) -> Crop:
    """The one square crop of a sequence (see the module docstring): the union of the head
    boxes of every frame's landmarks ``points`` (N, L, 2), grown by ``margin`` of its side,
    moved inside the ``width`` × ``height`` frame where it fits, resized to ``size`` px.

    >>> pts = np.array([[[100.0, 100.0], [140.0, 160.0]]])
    >>> c = steady_crop(pts, 640, 480, 256)
    >>> round(c.side, 1), c.size
    (127.4, 256)
    """
    boxes = head_boxes(np.asarray(points, dtype=np.float64), margins)
    x0, y0 = boxes[:, 0].min(), boxes[:, 1].min()
    x1, y1 = boxes[:, 2].max(), boxes[:, 3].max()
    side = max(x1 - x0, y1 - y0) * (1 + margin)
    cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    left, top = cx - 0.5 * side, cy - 0.5 * side
    # slide the square into the frame along each axis where it fits
    if side <= width:
        left = min(max(left, 0.0), width - side)
    if side <= height:
        top = min(max(top, 0.0), height - side)
    return Crop(float(left), float(top), float(side), int(size))
