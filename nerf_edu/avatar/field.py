r"""The avatar field of INSTA {cite}`zielonka2023insta`: samples near the tracked mesh, mapped to
the canonical space, looked up in a hash grid, conditioned on the expression.

For a camera ray of frame :math:`f` with samples :math:`\mathbf p_i = \mathbf o + t_i\mathbf d`:

1. **skip** — samples farther than :math:`\epsilon` (INSTA: 2.5 cm) from the frame's tracked mesh
   are dropped before anything is evaluated (:func:`nerf_edu.avatar.band.march_rays`). A
   conservative voxel band (:class:`~nerf_edu.avatar.band.BandGrid`) discards most of them
   without a nearest-triangle query; the exact query (:mod:`nerf_edu.avatar.bvh`) decides the
   rest.
2. **deform** — each kept sample is mapped through its nearest triangle,
   :math:`\mathbf p' = a' + M'M^{-1}(\mathbf p - a)`, and its view direction rotated,
   :math:`\mathbf d' = T'T^\top\mathbf d` (:mod:`nerf_edu.avatar.deform`).
3. **field** — :class:`AvatarField`:

   .. math::
       (\tilde\sigma, \mathbf h) = \mathrm{MLP}_\sigma\bigl(\mathrm{enc}(\hat{\mathbf p}'),\
       \mathbf e\,m(\mathbf p')\bigr),\quad \sigma = e^{\tilde\sigma},\quad
       \mathbf c = \mathrm{sigmoid}\bigl(\mathrm{MLP}_c(\tilde\sigma, \mathbf h,
       Y(\mathbf d'))\bigr)

   with ``enc`` a :class:`~nerf_edu.fields.HashGrid` on the canonical box, :math:`\mathbf e`
   the first 16 expression coefficients and :math:`m` the conditioning mask:
   ``"mouth"`` — 1 inside the canonical mouth sphere (:func:`mouth_region`), 0 elsewhere
   (INSTA feeds the expression only to the mouth region and a constant elsewhere);
   ``"everywhere"`` — 1; ``"none"`` — 0. :math:`Y` are the degree-4 spherical harmonics.
4. **composite** — the kept samples of each ray, front to back, by NeRF's eq. 3 on packed
   samples (:func:`nerf_edu.render.packed.composite_packed`); a dropped sample has
   :math:`\sigma = 0` by construction, so it contributes nothing.

A **static NeRF** baseline is the same field on world coordinates with no expression
(``deform=False``): it cannot follow the head's motion, which is what the chapter measures.

>>> field = AvatarField.from_config({"encoding": {"otype": "HashGrid", "n_levels": 4,
...     "n_features_per_level": 2, "log2_hashmap_size": 12, "base_resolution": 8,
...     "per_level_scale": 2.0}, "aabb": [[-0.1, -0.1, -0.1], [0.1, 0.1, 0.1]],
...     "expression": "everywhere"})
>>> out = field(torch.zeros(5, 3), torch.tensor([0.0, 0.0, 1.0]).expand(5, 3), torch.zeros(16))
>>> out.sigma.shape, out.rgb.shape, out.rgb.dtype
(torch.Size([5]), torch.Size([5, 3]), torch.float32)
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from nerf_edu.avatar.band import RaySamples
from nerf_edu.fields.encoding import make_encoding
from nerf_edu.fields.field import FieldOutput
from nerf_edu.fields.hashgrid import HashGrid
from nerf_edu.fields.mlp import MLP
from nerf_edu.fields.ngp import trunc_exp
from nerf_edu.render.packed import composite_packed

__all__ = [
    "CONDITIONING",
    "CPU_HASHGRID",
    "DEFAULT_AVATAR_CONFIG",
    "INSTA_HASHGRID",
    "AvatarField",
    "mouth_region",
    "render_samples",
]

#: Expression conditioning modes of :class:`AvatarField`.
CONDITIONING = ("mouth", "everywhere", "none")

#: INSTA's grid: 16 levels × 8 features, T = 2^18, N_min = 16 (tiny-cuda-nn).
INSTA_HASHGRID: dict[str, Any] = {"otype": "HashGrid", "n_levels": 16, "n_features_per_level": 8,
                                  "log2_hashmap_size": 18, "base_resolution": 16,
                                  "finest_resolution": 2048}

#: The CPU default: same structure, 9 levels × 2 features, T = 2^16, N 16..256 over the
#: canonical box (≈ 1.4 mm cells on a 0.35 m box: half a pixel's footprint on a head filling
#: 128 px, so a texture that changes from pixel to pixel — skin pattern, hair strands — can be
#: held; N = 128 held only about a pixel and blurred it). Per step the optimiser touches the
#: whole table, so a small T is what keeps CPU steps fast.
CPU_HASHGRID: dict[str, Any] = {"otype": "HashGrid", "n_levels": 9, "n_features_per_level": 2,
                                "log2_hashmap_size": 16, "base_resolution": 16,
                                "finest_resolution": 256}

DEFAULT_AVATAR_CONFIG: dict[str, Any] = {
    "encoding": CPU_HASHGRID,
    "dir_encoding": {"otype": "SphericalHarmonics", "degree": 4},
    "density_mlp": {"width": 64, "depth": 1},
    "color_mlp": {"width": 64, "depth": 2},
    "n_geo_features": 15,
    "n_expressions": 16,
    "expression": "mouth",
    "mouth_center": None,
    "mouth_radius": 0.04,
    "density_bias": 2.0,
    "aabb": None,
}


# --------------------------------------------------------------------------------------------
# The mouth region (a rule on the canonical geometry)
# --------------------------------------------------------------------------------------------


def mouth_region(canonical_vertices: np.ndarray) -> np.ndarray:
    r"""Centre of the canonical mouth sphere: 2.5 cm below and 1 cm behind the nose tip,
    :math:`\mathbf c_m = \mathbf x_\text{nose} + (0, -0.025, -0.01)` m, where the nose tip is
    the canonical vertex of largest :math:`z` (heads face +z, +y up, metres — the layout of
    INSTA's FLAME meshes, the ICT head and the built-in head). INSTA selects FLAME's
    mouth vertices by id; this rule needs no vertex ids, so it serves any head mesh. With the
    default radius 4 cm the sphere holds the lips, the mouth interior and the chin.

    >>> v = np.array([[0.0, 0.0, 0.1], [0.05, 0.0, 0.0], [0.0, 0.1, 0.0]])
    >>> mouth_region(v).round(6).tolist()
    [0.0, -0.025, 0.09]
    """
    v = np.asarray(canonical_vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"mouth_region: 'canonical_vertices' must be (V, 3), got {v.shape}")
    nose = v[np.argmax(v[:, 2])]
    return nose + np.array([0.0, -0.025, -0.01])


# --------------------------------------------------------------------------------------------
# The field
# --------------------------------------------------------------------------------------------


class AvatarField(nn.Module):
    r"""Hash grid on canonical points + expression code → density MLP → (SH directions +
    features) → colour MLP (see the module docstring).

    forward: ``points`` (N, 3) canonical (or world, for the static baseline), ``dirs`` (N, 3)
    unit, ``expression`` (N, K) or (K,) → :class:`~nerf_edu.fields.field.FieldOutput`
    (sigma (N,) per metre, rgb (N, 3) in [0, 1]), in the field's dtype. Points outside the
    box get :math:`\sigma = 0`.
    """

    DEFAULTS = DEFAULT_AVATAR_CONFIG

    def __init__(self, config: Mapping[str, Any]) -> None:
        super().__init__()
        cfg = {**copy.deepcopy(self.DEFAULTS), **dict(config)}
        if cfg["expression"] not in CONDITIONING:
            raise ValueError(f"AvatarField: 'expression' must be one of {CONDITIONING}, got "
                             f"{cfg['expression']!r}")
        if cfg["aabb"] is None:
            raise ValueError("AvatarField: 'aabb' is required ([[xmin, ymin, zmin], [xmax, ymax, "
                             "zmax]] of the canonical mesh, grown by the distance threshold)")
        if cfg["expression"] == "mouth" and cfg["mouth_center"] is None:
            raise ValueError("AvatarField: expression 'mouth' needs 'mouth_center' (3 numbers, "
                             "canonical metres; see mouth_region)")
        aabb = torch.as_tensor(cfg["aabb"], dtype=torch.float32)
        if aabb.shape != (2, 3) or not bool(torch.all(aabb[1] > aabb[0])):
            raise ValueError(f"AvatarField: 'aabb' must be 2x3 with max > min, got {cfg['aabb']}")
        self.cfg = cfg
        self.encoding = HashGrid.from_config(cfg["encoding"])
        self.dir_encoding = make_encoding(cfg["dir_encoding"], 3)
        self.n_expressions = int(cfg["n_expressions"]) if cfg["expression"] != "none" else 0
        n_geo = int(cfg["n_geo_features"])
        self.density_mlp = MLP(self.encoding.out_dim + self.n_expressions, 1 + n_geo,
                               **cfg["density_mlp"])
        self.color_mlp = MLP(1 + n_geo + self.dir_encoding.out_dim, 3, out_activation="sigmoid",
                             **cfg["color_mlp"])
        with torch.no_grad():  # start slightly opaque: gradients reach the density at once
            self.density_mlp.net[-2].bias[0] = float(cfg["density_bias"])
        self.register_buffer("aabb", aabb, persistent=False)
        centre = cfg["mouth_center"] if cfg["mouth_center"] is not None else [0.0, 0.0, 0.0]
        self.register_buffer("mouth_center", torch.tensor(centre, dtype=torch.float32),
                             persistent=False)

    @classmethod
    def from_config(cls, config: Mapping[str, Any] | None = None) -> AvatarField:
        config = dict(config or {})
        unknown = set(config) - set(cls.DEFAULTS)
        if unknown:
            raise ValueError(f"AvatarField config: unknown field(s) {sorted(unknown)}; allowed: "
                             f"{sorted(cls.DEFAULTS)}")
        return cls(config)

    @property
    def config(self) -> dict[str, Any]:
        return copy.deepcopy(self.cfg)

    def n_params(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def param_groups(self, lr: float, weight_decay: float = 1e-6) -> list[dict]:
        """The grid without weight decay, the MLPs with a little (instant-ngp's groups)."""
        mlps = list(self.density_mlp.parameters()) + list(self.color_mlp.parameters())
        return [{"params": list(self.encoding.parameters()), "lr": lr, "weight_decay": 0.0},
                {"params": mlps, "lr": lr, "weight_decay": weight_decay}]

    def condition(self, points: Tensor, expression: Tensor) -> Tensor:
        r"""The expression input :math:`\mathbf e\,m(\mathbf p')` (N, K): ``"everywhere"`` —
        the coefficients; ``"mouth"`` — the coefficients inside the sphere of radius
        ``mouth_radius`` around ``mouth_center``, the constant 0 outside."""
        e = expression.to(points.dtype).expand(points.shape[0], self.n_expressions)
        if self.cfg["expression"] == "mouth":
            inside = (points - self.mouth_center.to(points)).norm(dim=-1) <= self.cfg[
                "mouth_radius"]
            e = e * inside[:, None].to(e.dtype)
        return e

    def forward(self, points: Tensor, dirs: Tensor, expression: Tensor | None = None
                ) -> FieldOutput:
        if points.ndim != 2 or points.shape[-1] != 3 or dirs.shape != points.shape:
            raise ValueError(f"AvatarField: points and dirs must both be (N, 3), got "
                             f"{tuple(points.shape)} and {tuple(dirs.shape)}")
        lo, hi = self.aabb.to(points)
        x = (points - lo) / (hi - lo)
        inside = ((x >= 0) & (x <= 1)).all(dim=-1)
        feats = self.encoding(x).to(points.dtype)
        if self.n_expressions:
            if expression is None:
                raise ValueError("AvatarField: this field is expression-conditioned; pass "
                                 "'expression' (K,) or (N, K)")
            feats = torch.cat([feats, self.condition(points, expression)], dim=-1)
        h = self.density_mlp(feats)
        sigma = trunc_exp(h[:, 0]) * inside.to(h.dtype)
        rgb = self.color_mlp(torch.cat([h, self.dir_encoding(dirs).to(h.dtype)], dim=-1))
        return FieldOutput(sigma, rgb)


# --------------------------------------------------------------------------------------------
# Rendering packed samples
# --------------------------------------------------------------------------------------------


def render_samples(field: AvatarField, samples: RaySamples, expression: Tensor | None,
                   background: Tensor | float | None = None):
    r"""Query ``field`` at the kept samples of a batch of rays and composite them per ray
    (NeRF eq. 3): :math:`\hat C_r = \sum_{i\in r} T_i\alpha_i\mathbf c_i + T_r\,\mathbf c_{bg}`.

    ``samples`` a :class:`~nerf_edu.avatar.band.RaySamples`; ``expression`` (R, K) per ray,
    (K,), or None; returns the :class:`~nerf_edu.render.composite.CompositeResult` (rgb (R, 3),
    opacity (R,), ...). A ray without samples gets the background and opacity 0.
    """
    if expression is not None and expression.ndim == 2:
        expression = expression[samples.ray_indices]
    out = field(samples.points, samples.directions, expression)
    return composite_packed(out.sigma, out.rgb, samples.t_starts, samples.t_ends,
                            samples.ray_indices, samples.n_rays, background=background)
