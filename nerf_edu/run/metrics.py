r"""Image quality of rendered views: PSNR and SSIM.

PSNR of an image with values in [0, 1]: :math:`\mathrm{PSNR} = -10\log_{10}\mathrm{MSE}` (dB).
SSIM (Wang et al. 2004) comes from scikit-image's ``structural_similarity`` with its defaults
(7x7 uniform window) on RGB in [0, 1].

>>> import torch
>>> round(psnr(torch.full((4, 4, 3), 0.5), torch.full((4, 4, 3), 0.6)), 3)
20.0
"""

from __future__ import annotations

import math

import numpy as np
import torch

__all__ = ["masked_psnr", "mse_to_psnr", "psnr", "ssim"]


def mse_to_psnr(mse: float) -> float:
    r""":math:`-10\log_{10}\mathrm{MSE}` for images in [0, 1] (inf for MSE 0).

    >>> mse_to_psnr(0.01)
    20.0
    """
    return math.inf if mse <= 0 else -10.0 * math.log10(mse)


def psnr(image: torch.Tensor, target: torch.Tensor) -> float:
    """PSNR in dB of ``image`` against ``target``, both (..., 3) in [0, 1]."""
    if image.shape != target.shape:
        raise ValueError(f"psnr: shapes differ, {tuple(image.shape)} vs {tuple(target.shape)}")
    mse = torch.mean((image.double() - target.double()) ** 2).item()
    return mse_to_psnr(mse)


def masked_psnr(image: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> float:
    """PSNR in dB over the pixels where ``mask`` (...) is true, of ``image`` against
    ``target`` (..., 3) in [0, 1] (nan when the mask is empty).

    >>> img, ref = torch.zeros(2, 2, 3), torch.zeros(2, 2, 3)
    >>> ref[0, 0] = 0.1
    >>> round(masked_psnr(img, ref, torch.tensor([[True, False], [False, False]])), 6)
    20.0
    """
    m = mask.to(torch.bool)
    if not bool(m.any()):
        return math.nan
    diff = (image.double() - target.double())[m]
    return mse_to_psnr(torch.mean(diff**2).item())


def ssim(image: torch.Tensor, target: torch.Tensor) -> float:
    """Mean SSIM of two (H, W, 3) images in [0, 1] (scikit-image, ``data_range=1``)."""
    from skimage.metrics import structural_similarity

    a = image.detach().cpu().double().clamp(0, 1).numpy()
    b = target.detach().cpu().double().numpy()
    win = min(7, *(s if s % 2 else s - 1 for s in a.shape[:2]))
    return float(structural_similarity(a, b, channel_axis=-1, data_range=1.0, win_size=win)
                 if win >= 3 else np.nan)
