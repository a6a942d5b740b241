"""Input encodings of a radiance field: positional (frequency) encoding and spherical harmonics.

An MLP fed raw coordinates learns low frequencies first and high frequencies very slowly (the
*spectral bias* of {cite}`rahaman2019`); NeRF {cite}`mildenhall2020nerf` therefore feeds it
:math:`\\gamma(p)`, a bank of sines and cosines of the coordinates, and {cite}`tancik2020` explains
why this works (the encoding turns the network's neural tangent kernel into a stationary kernel
whose bandwidth is set by the highest frequency). View directions are encoded either the same way
or, as in instant-ngp {cite}`mueller2022instant`, by real spherical harmonics.

Every encoding is a :class:`torch.nn.Module` mapping ``(..., D) -> (..., out_dim)`` with an
``out_dim`` attribute and a ``config`` dict in the tiny-cuda-nn style (``{"otype": ...}``) that
:func:`make_encoding` turns back into the same module.

>>> enc = make_encoding({"otype": "Frequency", "n_frequencies": 10})
>>> enc.out_dim
63
>>> enc(torch.zeros(5, 3)).shape
torch.Size([5, 63])
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import torch
from torch import nn

__all__ = [
    "FREQUENCY_VARIANTS",
    "FrequencyEncoding",
    "IdentityEncoding",
    "SHEncoding",
    "make_encoding",
]

#: The three frequency ladders Chapter 3 compares (see :class:`FrequencyEncoding`).
FREQUENCY_VARIANTS = ("nerf", "seed")


def _compute_dtype(dtype: torch.dtype) -> torch.dtype:
    """float16/bfloat16 inputs are encoded in float32 (2^k·p overflows float16 for k ≥ 16, and
    its 11-bit mantissa leaves no digits for sin of large arguments); the result is cast back."""
    return torch.float64 if dtype == torch.float64 else torch.float32


class FrequencyEncoding(nn.Module):
    r"""Positional encoding :math:`\gamma` of NeRF's eq. (4), applied to every coordinate.

    variant ``"nerf"`` (the paper, and NeRF's official code when ``scale=1``):

    .. math::
        \gamma(p) = \bigl(p,\ \sin(2^0 s p), \cos(2^0 s p),\ \dots,\
                    \sin(2^{L-1} s p), \cos(2^{L-1} s p)\bigr),

    with :math:`s = \pi` in the paper {cite}`mildenhall2020nerf` and :math:`s = 1` in the
    authors' released code (``freq_bands = 2.**torch.linspace(0., L-1, L)``, no π).

    variant ``"seed"`` (the seed lecture): sine and cosine in pairs at the same frequency
    :math:`2^k`, without π, for :math:`k = 0 \dots 2L-1`:

    .. math::
        \gamma_\text{seed}(p) = \bigl(p,\ \sin(2^0 p), \cos(2^0 p), \dots,
                                \sin(2^{2L-1} p), \cos(2^{2L-1} p)\bigr).

    That is 2L frequencies and 4L numbers per coordinate — twice the paper's width — reaching
    :math:`2^{2L-1}`: for L = 10, 2^19 ≈ 5·10^5 radians per unit, far above what any image or
    scene sampled at a few hundred points per unit can hold (Chapter 3 measures it).
    ``scale`` multiplies every frequency in both variants (default: π for ``"nerf"``, 1 for
    ``"seed"``, as each is written).

    Layout (as NeRF's code): ``[p, sin(f_0 p), cos(f_0 p), sin(f_1 p), ...]`` where each entry is
    a block of D numbers, one per input coordinate. ``out_dim = D·(include_input + 2L)`` for
    ``"nerf"``, ``D·(include_input + 4L)`` for ``"seed"``.

    Args:
        L: number of octaves (``n_frequencies``), ≥ 0. L = 0 with ``include_input`` is the
           identity.
        include_input: prepend p itself (NeRF does).
        scale: common factor of the frequencies (``None``: the variant's own).
        variant: ``"nerf"`` or ``"seed"``.
        in_dim: D, the number of coordinates (3 for points, 1 for a signal, 2 for an image).

    Example (L = 1, D = 1, p = 0.25, s = π: sin(π/4) = cos(π/4) = 0.7071):

    >>> FrequencyEncoding(1, in_dim=1)(torch.tensor([[0.25]]))
    tensor([[0.2500, 0.7071, 0.7071]])
    """

    def __init__(
        self,
        L: int,
        include_input: bool = True,
        scale: float | None = None,
        variant: str = "nerf",
        in_dim: int = 3,
    ) -> None:
        super().__init__()
        if not isinstance(L, int) or isinstance(L, bool) or L < 0:
            raise ValueError(f"FrequencyEncoding: L (n_frequencies) must be an int >= 0, got {L!r}")
        if variant not in FREQUENCY_VARIANTS:
            raise ValueError(
                f"FrequencyEncoding: variant must be one of {FREQUENCY_VARIANTS}, got {variant!r}"
            )
        if not isinstance(in_dim, int) or in_dim < 1:
            raise ValueError(f"FrequencyEncoding: in_dim must be an int >= 1, got {in_dim!r}")
        if L == 0 and not include_input:
            raise ValueError("FrequencyEncoding: L = 0 without include_input encodes nothing")
        if scale is None:
            scale = math.pi if variant == "nerf" else 1.0
        if not (isinstance(scale, (int, float)) and math.isfinite(scale) and scale > 0):
            raise ValueError(f"FrequencyEncoding: scale must be a finite number > 0, got {scale!r}")
        self.L, self.include_input, self.scale = L, bool(include_input), float(scale)
        self.variant, self.in_dim = variant, in_dim
        # One frequency and one function (sin: False, cos: True) per entry of γ, in output order:
        # a sine and a cosine at each of the L (nerf) or 2L (seed) frequencies 2^k
        octaves = L if variant == "nerf" else 2 * L
        exponents = [k for k in range(octaves) for _ in (0, 1)]
        use_cos = [c for _ in range(octaves) for c in (False, True)]
        self.out_dim = in_dim * (int(self.include_input) + 2 * octaves)
        freqs = torch.tensor([2.0**e * self.scale for e in exponents], dtype=torch.float64)
        self.register_buffer("frequencies", freqs, persistent=False)
        self.register_buffer("use_cos", torch.tensor(use_cos, dtype=torch.bool), persistent=False)

    @property
    def max_frequency(self) -> float:
        """The highest angular frequency in γ (rad per unit of p): 2^(L-1)·s for ``"nerf"``,
        2^(2L-1)·s for ``"seed"``; 0 when L = 0."""
        return float(self.frequencies.max()) if self.L else 0.0

    @property
    def config(self) -> dict[str, Any]:
        return {
            "otype": "Frequency",
            "n_frequencies": self.L,
            "include_input": self.include_input,
            "scale": self.scale,
            "variant": self.variant,
        }

    def forward(self, p: torch.Tensor) -> torch.Tensor:
        """p: (..., D) → (..., out_dim)."""
        if p.shape[-1] != self.in_dim:
            raise ValueError(
                f"FrequencyEncoding: expected p of shape (..., {self.in_dim}), got "
                f"{tuple(p.shape)}; set in_dim={p.shape[-1]} when building the encoding"
            )
        if self.L == 0:
            return p
        work = _compute_dtype(p.dtype)
        x = p.to(work)[..., None, :] * self.frequencies.to(work)[:, None]  # (..., entries, D)
        mask = self.use_cos[:, None]
        features = torch.where(mask, torch.cos(x), torch.sin(x))
        features = features.flatten(-2).to(p.dtype)  # (..., entries·D), blocks of D per entry
        return torch.cat([p, features], dim=-1) if self.include_input else features

    def extra_repr(self) -> str:
        return (
            f"L={self.L}, include_input={self.include_input}, scale={self.scale:.6g}, "
            f"variant={self.variant!r}, in_dim={self.in_dim}, out_dim={self.out_dim}"
        )


class IdentityEncoding(nn.Module):
    """No encoding: ``(..., D) -> (..., D)``, the baseline of the spectral-bias experiments.

    >>> IdentityEncoding(2)(torch.ones(4, 2)).shape
    torch.Size([4, 2])
    """

    def __init__(self, in_dim: int = 3) -> None:
        super().__init__()
        if not isinstance(in_dim, int) or in_dim < 1:
            raise ValueError(f"IdentityEncoding: in_dim must be an int >= 1, got {in_dim!r}")
        self.in_dim = self.out_dim = in_dim

    @property
    def config(self) -> dict[str, Any]:
        return {"otype": "Identity"}

    def forward(self, p: torch.Tensor) -> torch.Tensor:
        if p.shape[-1] != self.in_dim:
            raise ValueError(
                f"IdentityEncoding: expected shape (..., {self.in_dim}), got {tuple(p.shape)}"
            )
        return p


# Real spherical harmonics up to band 3 as polynomials of the unit vector (x, y, z); the same
# constants and signs as tiny-cuda-nn / instant-ngp, i.e. with the Condon–Shortley phase:
#   Y_{l,0} = Y_l^0,  Y_{l,m} = √2 Re Y_l^m (m > 0),  Y_{l,-m} = √2 Im Y_l^m (m > 0),
# where Y_l^m is the complex orthonormal harmonic (scipy.special.sph_harm_y). Ordered m = -l..l.
_C0 = 0.28209479177387814  # 1/(2√π)
_C1 = 0.4886025119029199  # √(3/(4π))
_C2 = (1.0925484305920792, 0.31539156525252005, 0.5462742152960396)
_C3 = (
    0.5900435899266435,
    2.890611442640554,
    0.4570457994644658,
    0.3731763325901154,
    1.445305721320277,
)


def _sh_basis(d: torch.Tensor, degree: int) -> torch.Tensor:
    x, y, z = d.unbind(-1)
    out = [torch.full_like(x, _C0)]
    if degree > 1:
        out += [-_C1 * y, _C1 * z, -_C1 * x]
    if degree > 2:
        xx, yy, zz = x * x, y * y, z * z
        out += [
            _C2[0] * x * y,
            -_C2[0] * y * z,
            _C2[1] * (3.0 * zz - 1.0),
            -_C2[0] * x * z,
            _C2[2] * (xx - yy),
        ]
    if degree > 3:
        out += [
            _C3[0] * y * (yy - 3.0 * xx),
            _C3[1] * x * y * z,
            _C3[2] * y * (1.0 - 5.0 * zz),
            _C3[3] * z * (5.0 * zz - 3.0),
            _C3[2] * x * (1.0 - 5.0 * zz),
            _C3[4] * z * (xx - yy),
            _C3[0] * x * (3.0 * yy - xx),
        ]
    return torch.stack(out, dim=-1)


class SHEncoding(nn.Module):
    r"""Real spherical harmonics :math:`Y_{l,m}(\mathbf d)`, :math:`0 \le l < \text{degree}`,
    of unit directions — the view-direction encoding of instant-ngp {cite}`mueller2022instant`.

    ``degree`` counts the bands (tiny-cuda-nn's convention), so ``out_dim = degree**2``:
    1 → a constant, 4 → the 16 harmonics of bands 0–3. The basis is orthonormal on the sphere,
    :math:`\int_{S^2} Y_{l,m} Y_{l',m'}\,d\omega = \delta_{ll'}\delta_{mm'}`, with the
    Condon–Shortley phase and m ordered −l…l; entries equal
    :math:`\sqrt2\,\mathrm{Re}\,Y_l^m` (m > 0), :math:`Y_l^0`,
    :math:`\sqrt2\,\mathrm{Im}\,Y_l^{|m|}` (m < 0) of the complex harmonics.

    d: (..., 3) unit vectors (not renormalised here: a non-unit vector gives the polynomial,
    not the harmonic) → (..., degree²).

    Example: along +z only the m = 0 harmonics are non-zero, :math:`Y_{1,0} = \sqrt{3/4\pi}`:

    >>> SHEncoding(2)(torch.tensor([0.0, 0.0, 1.0]))
    tensor([0.2821, -0.0000, 0.4886, -0.0000])
    """

    def __init__(self, degree: int = 4) -> None:
        super().__init__()
        if not isinstance(degree, int) or isinstance(degree, bool) or not 1 <= degree <= 4:
            raise ValueError(
                f"SHEncoding: degree (number of bands) must be an int in 1..4, got {degree!r}"
            )
        self.degree = degree
        self.in_dim = 3
        self.out_dim = degree * degree

    @property
    def config(self) -> dict[str, Any]:
        return {"otype": "SphericalHarmonics", "degree": self.degree}

    def forward(self, d: torch.Tensor) -> torch.Tensor:
        if d.shape[-1] != 3:
            raise ValueError(
                f"SHEncoding: expected directions of shape (..., 3), got {tuple(d.shape)}"
            )
        work = _compute_dtype(d.dtype)
        return _sh_basis(d.to(work), self.degree).to(d.dtype)

    def extra_repr(self) -> str:
        return f"degree={self.degree}, out_dim={self.out_dim}"


def make_encoding(config: Mapping[str, Any] | None, in_dim: int = 3) -> nn.Module:
    """Build an encoding from a tiny-cuda-nn-style dict (what a run's ``config.json`` stores).

    - ``{"otype": "Frequency", "n_frequencies": L, "include_input": true, "scale": s,
      "variant": "nerf"}`` (all but ``otype`` optional; defaults: L = 10, include_input,
      variant "nerf", the variant's scale) → :class:`FrequencyEncoding`;
    - ``{"otype": "SphericalHarmonics", "degree": 4}`` → :class:`SHEncoding` (in_dim must be 3);
    - ``{"otype": "Identity"}`` or ``None`` → :class:`IdentityEncoding`.

    >>> make_encoding({"otype": "SphericalHarmonics", "degree": 3}).out_dim
    9
    """
    if config is None:
        return IdentityEncoding(in_dim)
    if not isinstance(config, Mapping) or "otype" not in config:
        raise ValueError(f"encoding config must be a dict with an 'otype' field, got {config!r}")
    cfg = dict(config)
    otype = cfg.pop("otype")
    allowed = {
        "Frequency": {"n_frequencies", "include_input", "scale", "variant"},
        "SphericalHarmonics": {"degree"},
        "Identity": set(),
    }
    if otype not in allowed:
        raise ValueError(f"encoding config: unknown otype {otype!r}; use one of {sorted(allowed)}")
    unknown = set(cfg) - allowed[otype]
    if unknown:
        raise ValueError(
            f"encoding config ({otype}): unknown field(s) {sorted(unknown)}; "
            f"allowed: {sorted(allowed[otype])}"
        )
    if otype == "Frequency":
        return FrequencyEncoding(
            int(cfg.get("n_frequencies", 10)),
            include_input=bool(cfg.get("include_input", True)),
            scale=cfg.get("scale"),
            variant=cfg.get("variant", "nerf"),
            in_dim=in_dim,
        )
    if otype == "SphericalHarmonics":
        if in_dim != 3:
            raise ValueError(f"encoding config: SphericalHarmonics needs in_dim 3, got {in_dim}")
        return SHEncoding(int(cfg.get("degree", 4)))
    return IdentityEncoding(in_dim)
