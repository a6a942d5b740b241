r"""The matte of each frame: the person off the background, then the torso off the person.

**Person.** mediapipe's selfie-segmentation model (bundled in its wheel) gives, per pixel, the
probability that it shows a person. It reads the image at 256² px, so its edge is soft and
a few pixels off; a **guided filter** (He et al. 2013, OpenCV's ``ximgproc.guidedFilter``)
moves that edge onto the image's own edges — locally the output is an affine function of the
image, :math:`\alpha_i \approx a_k^\top I_i + b_k` in every window :math:`k` — which is what
makes hair strands and the ear's outline crisp.

**Head, not torso.** The person includes the shoulders and the shirt, which no head model
reaches: an avatar trained on them would be asked to paint a torso with samples that are
skipped (they lie far from the mesh). INSTA removes them with a face-parsing network. Here
the tracked mesh decides, since it is at hand: a pixel stays in the matte when it lies within
``reach`` of the mesh's silhouette (hair beyond the scalp, the ear's rim) **and** not below the
lowest point of the silhouette in its column (or in a column within ``reach`` of it): what is
beneath the neck's end is torso. Both conditions are feathered over a few pixels.
:func:`head_matte` returns the head's alpha and what it removed, so that the tracker can say
how much of the person was torso.
"""

from __future__ import annotations

import numpy as np

__all__ = ["PersonSegmenter", "head_matte", "refine_matte"]


class PersonSegmenter:
    """mediapipe's selfie segmentation (the general 256² model)."""

    def __init__(self) -> None:
        from nerf_edu.track.landmarks import import_mediapipe

        mp = import_mediapipe()
        self._model = mp.solutions.selfie_segmentation.SelfieSegmentation(model_selection=0)

    def __call__(self, rgb: np.ndarray) -> np.ndarray:
        """(H, W) float32 in [0, 1]: the probability that each pixel of ``rgb`` shows a
        person."""
        out = self._model.process(np.ascontiguousarray(rgb)).segmentation_mask
        return np.clip(out, 0.0, 1.0).astype(np.float32)

    def close(self) -> None:
        self._model.close()


def refine_matte(mask: np.ndarray, rgb: np.ndarray, radius: int | None = None,
                 eps: float = 1e-4) -> np.ndarray:
    """The guided filter of ``mask`` (H, W) in [0, 1] with the image ``rgb`` (H, W, 3) uint8
    as guide, window radius ``radius`` px (default: 1/64 of the image side, at least 2) and
    regulariser ``eps`` (for a guide in [0, 1]: edges whose local variance is well above
    ``eps`` are kept)."""
    import cv2

    r = radius if radius is not None else max(2, round(rgb.shape[0] / 64))
    out = cv2.ximgproc.guidedFilter(np.ascontiguousarray(rgb), mask.astype(np.float32),
                                    int(r), float(eps) * 255.0**2)
    return np.clip(out, 0.0, 1.0)


def head_matte(person: np.ndarray, silhouette: np.ndarray, reach: float,
               feather: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """``(alpha, removed)`` (H, W) float32: the part of the ``person`` matte (H, W) that is
    head, and the part removed as torso (see the module docstring). ``silhouette`` (H, W) bool:
    pixels covered by the tracked mesh; ``reach`` px: how far from it hair may stand;
    ``feather`` px: the width of the soft edges.

    >>> person = np.ones((8, 8), np.float32)
    >>> sil = np.zeros((8, 8), bool); sil[1:4, 3:5] = True
    >>> a, r = head_matte(person, sil, reach=1.0, feather=0.5)
    >>> int(a.sum() > 0), bool(a[7].max() == 0), bool(np.allclose(a + r, person))
    (1, True, True)
    """
    import cv2
    from scipy.ndimage import maximum_filter1d

    h, w = person.shape
    if not silhouette.any():
        return np.zeros_like(person), person.astype(np.float32)
    dist = cv2.distanceTransform((~silhouette).astype(np.uint8), cv2.DIST_L2, 5)
    near = np.clip((reach - dist) / feather + 0.5, 0.0, 1.0)
    rows = np.arange(h)[:, None].repeat(w, 1)
    bottom = np.where(silhouette, rows, -1).max(0).astype(np.float64)  # lowest row per column
    bottom = maximum_filter1d(bottom, size=2 * int(np.ceil(reach)) + 1, mode="nearest")
    above = np.clip((bottom[None, :] - rows) / feather + 0.5, 0.0, 1.0)
    keep = (near * above).astype(np.float32)
    alpha = person * keep
    return alpha, (person - alpha).astype(np.float32)
