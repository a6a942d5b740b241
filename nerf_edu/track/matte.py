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
beneath the neck's end is torso. Hair grows on the head, not beside the neck: below the chin
the matte keeps only the mesh's own outline (the collar and the shoulders beside the neck
go). All conditions are feathered over a few pixels.
:func:`head_matte` returns the head's alpha and what it removed, so that the tracker can say
how much of the person was torso.
"""

from __future__ import annotations

import numpy as np

__all__ = ["PersonSegmenter", "SkinModel", "head_matte", "refine_matte"]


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


class SkinModel:
    r"""The colour of a person's skin: a Gaussian in the chroma plane :math:`(C_r, C_b)` of
    YCrCb (brightness left out, so that shading does not matter), fitted to pixels known to be
    skin — the face's, under the tracked mesh. :meth:`probability` is
    :math:`\exp(-\tfrac12 d^2/k^2)` of the Mahalanobis distance :math:`d` (``k`` = 3: a pixel
    three standard deviations from the skin's mean counts 0.61, one at six 0.14), used to tell
    the neck from a collar or a scarf, which the person's matte does not."""

    def __init__(self, pixels: np.ndarray) -> None:
        chroma = self._chroma(np.asarray(pixels, dtype=np.uint8).reshape(-1, 1, 3))
        self.mean = chroma.mean(0)
        self.inv = np.linalg.inv(np.cov(chroma.T) + 4.0 * np.eye(2))

    @staticmethod
    def _chroma(rgb: np.ndarray) -> np.ndarray:
        import cv2

        return cv2.cvtColor(rgb, cv2.COLOR_RGB2YCrCb).reshape(-1, 3)[:, 1:].astype(np.float64)

    def probability(self, rgb: np.ndarray, k: float = 3.0) -> np.ndarray:
        """(H, W) in [0, 1]: how skin-like each pixel of ``rgb`` (H, W, 3) uint8 is."""
        d = self._chroma(np.ascontiguousarray(rgb)) - self.mean
        m2 = np.einsum("ni,ij,nj->n", d, self.inv, d)
        return np.exp(-0.5 * m2 / k**2).reshape(rgb.shape[:2]).astype(np.float32)


def head_matte(person: np.ndarray, silhouette: np.ndarray, reach: float,
               feather: float = 2.0, head: np.ndarray | None = None,
               skin: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(alpha, removed)`` (H, W) float32: the part of the ``person`` matte (H, W) that is
    head, and the part removed as torso (see the module docstring). ``silhouette`` (H, W) bool:
    pixels covered by the tracked mesh; ``reach`` px: how far from it hair may stand —
    from ``head`` (H, W) bool, the silhouette of the mesh above the chin, when given (beside
    the neck stand the collar and the shoulders, not hair); ``skin`` (H, W) in [0, 1]: how
    skin-like each pixel is (:class:`SkinModel`): below the chin only skin stays (a collar
    over the neck goes); ``feather`` px: the width of the soft edges.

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
    grow = head if head is not None and head.any() else silhouette
    dist = cv2.distanceTransform((~grow).astype(np.uint8), cv2.DIST_L2, 5)
    near = np.clip((reach - dist) / feather + 0.5, 0.0, 1.0)
    if grow is not silhouette:  # the rest of the mesh (the neck) keeps only its own outline
        on = cv2.distanceTransform((~silhouette).astype(np.uint8), cv2.DIST_L2, 5)
        neck = np.clip((feather - on) / feather + 0.5, 0.0, 1.0)
        if skin is not None:  # and only its skin
            neck = neck * np.where(near > 0, 1.0, skin)
        near = np.maximum(near, neck)
    rows = np.arange(h)[:, None].repeat(w, 1)
    bottom = np.where(silhouette, rows, -1).max(0).astype(np.float64)  # lowest row per column
    bottom = maximum_filter1d(bottom, size=2 * int(np.ceil(reach)) + 1, mode="nearest")
    above = np.clip((bottom[None, :] - rows) / feather + 0.5, 0.0, 1.0)
    keep = (near * above).astype(np.float32)
    alpha = person * keep
    return alpha, (person - alpha).astype(np.float32)
