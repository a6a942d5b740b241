r"""Instant-NGP's multiresolution hash encoding {cite}`mueller2022instant`, in plain torch.

A point :math:`\mathbf x \in [0, 1]^3` is looked up on L grids of growing resolution. Level *l*
has resolution (paper, eq. 2–3)

.. math::
    N_l = \lfloor N_\text{min}\, b^l \rfloor, \qquad
    b = \exp\!\Big(\frac{\ln N_\text{max} - \ln N_\text{min}}{L - 1}\Big),

and vertices at the integer points of :math:`\mathbf x N_l`, i.e. :math:`(N_l + 1)^3` of them.
Each level owns a table of :math:`T_l = \min(T, (N_l + 1)^3)` feature vectors of F numbers. A
vertex :math:`\mathbf v = (v_0, v_1, v_2)` of a coarse level whose whole grid fits
(:math:`(N_l+1)^3 \le T`) is stored at its dense (row-major, x fastest) index
:math:`v_0 + v_1 (N_l+1) + v_2 (N_l+1)^2`; on the finer levels at its spatial hash (eq. 4)

.. math::
    h(\mathbf v) = \Big(\bigoplus_{i=0}^{2} v_i \pi_i\Big) \bmod T, \qquad
    \pi = (1,\ 2654435761,\ 805459861),

computed as tiny-cuda-nn does in uint32 arithmetic (here int64 masked to the low 32 bits, which
is the same number). The level's feature is the trilinear interpolation of its 8 surrounding
vertices, and the encoding is the concatenation over levels, ``out_dim = L·F``.

Convention: this is the paper's :math:`N_l = \lfloor N_\text{min} b^l \rfloor` with vertices at
:math:`\mathbf x N_l`. tiny-cuda-nn's code instead uses the scale
:math:`s_l = N_\text{min} b^l - 1`, a half-cell offset (:math:`\mathbf x s_l + 0.5`) and
``ceil(s_l) + 1`` vertices per axis, and rounds each level's table up to a multiple of 8 entries;
the difference shifts the grids by half a cell and changes the parameter count by well under 1%.

>>> enc = HashGrid.from_config({"otype": "HashGrid", "n_levels": 4, "n_features_per_level": 2,
...                             "log2_hashmap_size": 10, "base_resolution": 4,
...                             "per_level_scale": 2.0})
>>> enc.resolutions, enc.dense_levels, enc.out_dim
([4, 8, 16, 32], [True, True, False, False], 8)
>>> enc(torch.rand(5, 3)).shape
torch.Size([5, 8])
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import nn

from nerf_edu import kernels

__all__ = [
    "HASH_IMPLEMENTATIONS",
    "PRIMES",
    "HashGrid",
    "corner_offsets",
    "dense_index",
    "expected_collisions",
    "growth_factor",
    "hash_encode_reference",
    "level_resolutions",
    "spatial_hash",
    "trilinear_weights",
]

#: tiny-cuda-nn's primes π_i of the spatial hash (π_0 = 1 keeps x-neighbours coherent in memory).
PRIMES = (1, 2654435761, 805459861)
_MASK32 = 0xFFFFFFFF

#: ``"auto"`` (default): ``"fused"`` where it applies, else ``"scatter"``;
#: ``"fused"``: the fused CPU kernel of :mod:`nerf_edu.kernels` (one pass per level, no index
#: tensor; CPU, float32/64, no gradient with respect to the points, dense gradients);
#: ``"scatter"``: custom autograd.Function (fused ``embedding_bag`` forward, ``index_add_`` or
#: sparse backward) — the torch reference, and what runs on CUDA;
#: ``"autograd"``: plain indexing, torch differentiates it (materialises (P, L, 8, F) twice);
#: ``"embedding_bag"``: torch's fused weighted gather-sum (its backward is torch's own).
HASH_IMPLEMENTATIONS = ("auto", "fused", "scatter", "autograd", "embedding_bag")


# --------------------------------------------------------------------------------------------
# The equations, one function each
# --------------------------------------------------------------------------------------------


def growth_factor(base_resolution: float, finest_resolution: float, n_levels: int) -> float:
    r"""The per-level scale :math:`b = \exp\big((\ln N_\text{max} - \ln N_\text{min})/(L-1)\big)`
    (paper eq. 3). The paper's NeRF setting, N_min = 16, N_max = 2048 (×aabb_scale), L = 16:

    >>> round(growth_factor(16, 2048, 16), 6)
    1.381913
    """
    if n_levels < 2:
        raise ValueError(f"growth_factor: n_levels must be >= 2 to define b, got {n_levels}")
    if not 0 < base_resolution <= finest_resolution:
        raise ValueError(
            f"growth_factor: need 0 < base_resolution <= finest_resolution, got "
            f"{base_resolution} and {finest_resolution}"
        )
    return math.exp((math.log(finest_resolution) - math.log(base_resolution)) / (n_levels - 1))


def level_resolutions(n_levels: int, base_resolution: int, per_level_scale: float) -> list[int]:
    r""":math:`N_l = \lfloor N_\text{min} b^l \rfloor`, l = 0..L−1 (paper eq. 2).

    A tiny relative tolerance keeps exact products such as 16·2^3 from flooring to 127 when the
    floating-point power lands just below the integer.

    >>> level_resolutions(4, 16, 1.5)
    [16, 24, 36, 54]
    """
    out = []
    for level in range(n_levels):
        value = base_resolution * per_level_scale**level
        out.append(int(math.floor(value * (1 + 1e-12))))
    return out


def spatial_hash(vertices: torch.Tensor, log2_hashmap_size: int) -> torch.Tensor:
    r"""Spatial hash :math:`h(\mathbf v) = (v_0 \pi_0 \oplus v_1 \pi_1 \oplus v_2 \pi_2) \bmod T`.

    vertices: (..., 3) int64 grid coordinates (non-negative) → (...,) int64 in [0, T), T = 2^log2.
    The products are taken modulo 2^32, as tiny-cuda-nn's uint32 arithmetic does: int64
    products (wrapping modulo 2^64 if they ever overflow) have the same low 32 bits.

    >>> spatial_hash(torch.tensor([[1, 0, 0], [0, 1, 0], [1, 1, 1]]), 32).tolist()
    [1, 2654435761, 2922720805]
    """
    if vertices.shape[-1] != 3 or vertices.dtype != torch.int64:
        raise ValueError(
            f"spatial_hash: vertices must be int64 of shape (..., 3), got {vertices.dtype} "
            f"{tuple(vertices.shape)}"
        )
    if not 1 <= log2_hashmap_size <= 32:
        raise ValueError(
            f"spatial_hash: log2_hashmap_size must be in 1..32, got {log2_hashmap_size}"
        )
    v = vertices
    h = (v[..., 0] * PRIMES[0]) ^ (v[..., 1] * PRIMES[1]) ^ (v[..., 2] * PRIMES[2])
    return (h & _MASK32) & ((1 << log2_hashmap_size) - 1)


def dense_index(vertices: torch.Tensor, resolution: int) -> torch.Tensor:
    r"""Row-major index :math:`v_0 + v_1 (N+1) + v_2 (N+1)^2` of a vertex of an N-cell grid.

    >>> dense_index(torch.tensor([[1, 2, 3]]), 4).tolist()
    [86]
    """
    n = resolution + 1
    return vertices[..., 0] + n * (vertices[..., 1] + n * vertices[..., 2])


def corner_offsets(device: torch.device | str | None = None) -> torch.Tensor:
    """The 8 corners of the unit cube as int64 (8, 3), corner c = (c & 1, c >> 1 & 1, c >> 2 & 1).

    >>> corner_offsets()[[0, 1, 2, 7]].tolist()
    [[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 1]]
    """
    c = torch.arange(8, device=device)
    return torch.stack([c & 1, (c >> 1) & 1, (c >> 2) & 1], dim=-1)


def trilinear_weights(frac: torch.Tensor) -> torch.Tensor:
    r"""Trilinear weights :math:`w_c = \prod_i (c_i f_i + (1 - c_i)(1 - f_i))` of the 8 corners.

    frac: (..., 3) position inside the cell in [0, 1] → (..., 8), summing to 1.

    >>> trilinear_weights(torch.tensor([0.25, 0.5, 1.0])).tolist()
    [0.0, 0.0, 0.0, 0.0, 0.375, 0.125, 0.375, 0.125]
    """
    bits = corner_offsets(frac.device).to(frac.dtype)  # (8, 3)
    f = frac.unsqueeze(-2)  # (..., 1, 3)
    return torch.prod(bits * f + (1 - bits) * (1 - f), dim=-1)


def expected_collisions(n_vertices: int | float, table_size: int | float) -> float:
    r"""Vertices expected to share a slot with an earlier one when V vertices are hashed
    uniformly into T slots: :math:`V - T\,(1 - (1 - 1/T)^V)` (the occupied-slot count of
    balls in bins).

    >>> round(expected_collisions(2**10, 2**10), 1)
    376.5
    """
    v, t = float(n_vertices), float(table_size)
    return v - t * -math.expm1(v * math.log1p(-1.0 / t)) if t > 1 else max(v - 1.0, 0.0)


# --------------------------------------------------------------------------------------------
# The slow, obviously-correct reference (tests and the chapter compare against it)
# --------------------------------------------------------------------------------------------


def hash_encode_reference(
    points: torch.Tensor,
    tables: Sequence[torch.Tensor],
    resolutions: Sequence[int],
    log2_hashmap_size: int,
) -> torch.Tensor:
    """The hash encoding one point, one level, one corner at a time, in Python floats/ints.

    points: (P, 3) in [0, 1]; tables[l]: (T_l, F) → (P, L·F). Use only for a few points.
    """
    t = 1 << log2_hashmap_size
    out = torch.zeros(points.shape[0], sum(tab.shape[1] for tab in tables), dtype=points.dtype)
    for p in range(points.shape[0]):
        col = 0
        for table, n in zip(tables, resolutions, strict=True):
            feat = torch.zeros(table.shape[1], dtype=points.dtype)
            x = [min(max(float(points[p, i]), 0.0), 1.0) * n for i in range(3)]
            lo = [min(int(math.floor(xi)), n - 1) for xi in x]
            for cz in (0, 1):
                for cy in (0, 1):
                    for cx in (0, 1):
                        v = (lo[0] + cx, lo[1] + cy, lo[2] + cz)
                        w = 1.0
                        for vi, xi in zip(v, x, strict=True):
                            w *= 1.0 - abs(xi - vi)
                        if (n + 1) ** 3 <= t:
                            index = v[0] + (n + 1) * v[1] + (n + 1) ** 2 * v[2]
                        else:
                            index = ((v[0] * PRIMES[0]) ^ (v[1] * PRIMES[1]) ^ (v[2] * PRIMES[2]))
                            index = (index % 2**32) % t
                        feat = feat + w * table[index]
            out[p, col : col + table.shape[1]] = feat
            col += table.shape[1]
    return out


# --------------------------------------------------------------------------------------------
# The fast path: every level and every corner in one gather
# --------------------------------------------------------------------------------------------


class _HashGather(torch.autograd.Function):
    r"""Weighted gather :math:`y_{p,l} = \sum_c w_{p,l,c}\, \Theta[i_{p,l,c}]` with a scatter
    backward: :math:`\partial L/\partial \Theta = \sum_{p,l,c} w_{p,l,c}\,
    \partial L/\partial y_{p,l}` at rows :math:`i_{p,l,c}` (``index_add_``, or a sparse COO
    tensor when ``sparse``), and :math:`\partial L/\partial w_{p,l,c} = \Theta[i_{p,l,c}] \cdot
    \partial L/\partial y_{p,l}` (which the caller chains to the points)."""

    @staticmethod
    def forward(ctx, table, index, weights, sparse):  # noqa: D401 - torch signature
        # table (R, F), index (P, L, 8) int64, weights (P, L, 8) -> (P, L, F); torch's fused
        # weighted gather-sum, without materialising the (P, L, 8, F) gathered corners
        p, n_levels, _ = index.shape
        out = nn.functional.embedding_bag(
            index.reshape(p * n_levels, 8), table,
            per_sample_weights=weights.reshape(p * n_levels, 8), mode="sum",
        ).reshape(p, n_levels, table.shape[1])
        ctx.save_for_backward(table, index, weights)
        ctx.sparse = sparse
        return out

    @staticmethod
    def backward(ctx, grad_out):
        table, index, weights = ctx.saved_tensors
        grad_table = grad_weights = None
        if ctx.needs_input_grad[0]:
            values = (weights.unsqueeze(-1) * grad_out.unsqueeze(-2)).reshape(-1, table.shape[1])
            flat = index.reshape(-1)
            if ctx.sparse:
                grad_table = torch.sparse_coo_tensor(
                    flat.unsqueeze(0), values, table.shape, check_invariants=False
                )
            else:
                grad_table = torch.zeros_like(table).index_add_(0, flat, values)
        if ctx.needs_input_grad[2]:
            grad_weights = torch.einsum("plcf,plf->plc", table[index], grad_out)
        return grad_table, None, grad_weights, None


class HashGrid(nn.Module):
    r"""Multiresolution hash encoding (see the module docstring for the equations).

    Args:
        n_levels: L (instant-ngp: 16).
        n_features_per_level: F (instant-ngp: 2).
        log2_hashmap_size: log2 T (instant-ngp: 19; its Fig. 2 uses 14 and 19).
        base_resolution: N_min (instant-ngp: 16).
        per_level_scale: b; or give ``finest_resolution`` N_max instead and b follows from eq. 3.
        implementation: one of :data:`HASH_IMPLEMENTATIONS` (same numbers, different speed).
        sparse_grad: the table's gradient as a sparse COO tensor holding only the rows a batch
            touched (for ``torch.optim.SparseAdam``), instead of a dense (ΣT_l, F) tensor.
        dtype: of the table (float32 default; float64 for gradcheck).

    Parameters: one flat table ``params`` of shape (Σ_l T_l, F), level l at rows
    ``offsets[l] : offsets[l] + T_l``, initialised uniform in ±1e-4 as instant-ngp.

    forward: points (..., 3) in [0, 1]^3 (clamped to it) → (..., L·F) in the table's dtype,
    level-major (level 0's F features first).
    """

    def __init__(
        self,
        n_levels: int = 16,
        n_features_per_level: int = 2,
        log2_hashmap_size: int = 19,
        base_resolution: int = 16,
        per_level_scale: float | None = None,
        finest_resolution: int | None = None,
        *,
        implementation: str = "auto",
        sparse_grad: bool = False,
        dtype: torch.dtype = torch.float32,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        for name, value, low, high in (
            ("n_levels", n_levels, 1, 64),
            ("n_features_per_level", n_features_per_level, 1, 64),
            ("log2_hashmap_size", log2_hashmap_size, 1, 32),
            ("base_resolution", base_resolution, 1, 2**20),
        ):
            if not isinstance(value, int) or isinstance(value, bool) or not low <= value <= high:
                raise ValueError(f"HashGrid: {name} must be an int in {low}..{high}, got {value!r}")
        if (per_level_scale is None) == (finest_resolution is None) and n_levels > 1:
            raise ValueError(
                "HashGrid: give exactly one of per_level_scale (b) and finest_resolution (N_max)"
            )
        if per_level_scale is None:
            per_level_scale = (
                1.0 if n_levels == 1
                else growth_factor(base_resolution, finest_resolution, n_levels)
            )
        if not per_level_scale >= 1.0:
            raise ValueError(f"HashGrid: per_level_scale must be >= 1, got {per_level_scale}")
        if implementation not in HASH_IMPLEMENTATIONS:
            raise ValueError(
                f"HashGrid: implementation must be one of {HASH_IMPLEMENTATIONS}, "
                f"got {implementation!r}"
            )
        self.n_levels, self.n_features_per_level = n_levels, n_features_per_level
        self.log2_hashmap_size, self.base_resolution = log2_hashmap_size, base_resolution
        self.per_level_scale = float(per_level_scale)
        self.implementation, self.sparse_grad = implementation, sparse_grad
        self.in_dim, self.out_dim = 3, n_levels * n_features_per_level
        self.table_size = 1 << log2_hashmap_size
        self.resolutions = level_resolutions(n_levels, base_resolution, self.per_level_scale)
        self.dense_levels = [(n + 1) ** 3 <= self.table_size for n in self.resolutions]
        self.level_sizes = [min(self.table_size, (n + 1) ** 3) for n in self.resolutions]
        offsets = [0]
        for size in self.level_sizes[:-1]:
            offsets.append(offsets[-1] + size)
        self.offsets = offsets
        self.n_dense = sum(self.dense_levels)  # the coarse levels come first
        params = torch.empty(sum(self.level_sizes), n_features_per_level, dtype=dtype)
        params.uniform_(-1e-4, 1e-4, generator=generator)
        self.params = nn.Parameter(params)
        self.register_buffer("_res", torch.tensor(self.resolutions, dtype=torch.int64), False)
        self.register_buffer("_offsets", torch.tensor(offsets, dtype=torch.int64), False)
        self.register_buffer("_dense", torch.tensor(self.dense_levels, dtype=torch.bool), False)

    # -- configuration ------------------------------------------------------------------------

    @classmethod
    def from_config(cls, config: Mapping[str, Any], **kwargs: Any) -> HashGrid:
        """Build from a tiny-cuda-nn-style dict ``{"otype": "HashGrid", "n_levels",
        "n_features_per_level", "log2_hashmap_size", "base_resolution", "per_level_scale"}``
        (``"finest_resolution"`` may replace ``"per_level_scale"``); keyword arguments such as
        ``implementation`` pass through."""
        cfg = dict(config)
        if cfg.pop("otype", "HashGrid") != "HashGrid":
            raise ValueError(f"HashGrid.from_config: otype must be 'HashGrid', got {config!r}")
        allowed = {"n_levels", "n_features_per_level", "log2_hashmap_size", "base_resolution",
                   "per_level_scale", "finest_resolution"}
        unknown = set(cfg) - allowed
        if unknown:
            raise ValueError(
                f"HashGrid config: unknown field(s) {sorted(unknown)}; allowed: {sorted(allowed)}"
            )
        if "per_level_scale" not in cfg and "finest_resolution" not in cfg:
            cfg["per_level_scale"] = 2.0
        return cls(**cfg, **kwargs)

    @property
    def config(self) -> dict[str, Any]:
        """The dict that :meth:`from_config` rebuilds this encoding from (JSON-serialisable)."""
        return {
            "otype": "HashGrid",
            "n_levels": self.n_levels,
            "n_features_per_level": self.n_features_per_level,
            "log2_hashmap_size": self.log2_hashmap_size,
            "base_resolution": self.base_resolution,
            "per_level_scale": self.per_level_scale,
        }

    def n_params(self) -> int:
        """Σ_l T_l · F trainable numbers."""
        return self.params.numel()

    def memory_bytes(self) -> int:
        """Bytes of the table (the Adam state triples it during training)."""
        return self.params.numel() * self.params.element_size()

    def level_tables(self) -> list[torch.Tensor]:
        """Views of each level's (T_l, F) table."""
        return [self.params[o : o + s] for o, s in zip(self.offsets, self.level_sizes, strict=True)]

    def extra_repr(self) -> str:
        return (
            f"L={self.n_levels}, F={self.n_features_per_level}, T=2^{self.log2_hashmap_size}, "
            f"N={self.resolutions[0]}..{self.resolutions[-1]} (b={self.per_level_scale:.4g}), "
            f"dense levels={self.n_dense}, params={self.n_params()}"
        )

    # -- indexing -----------------------------------------------------------------------------

    def corners(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Table rows and trilinear weights of the 8 corners of every level.

        points: (P, 3) → index (P, L, 8) int64 rows of ``params``, weights (P, L, 8) in the
        points' dtype (differentiable with respect to the points); corner c has offset
        (c & 1, c >> 1 & 1, c >> 2 & 1) as in :func:`corner_offsets`.

        Both the hash (an XOR of one term per axis; the mask distributes over XOR) and the
        dense index (a sum of one term per axis) and the weights (a product of one factor per
        axis) separate by axis, so each is formed from (P, L, 3, 2) per-axis terms and
        broadcast to the 8 corners once, instead of computing on (P, L, 8, 3) vertices.
        """
        res = self._res.to(points.dtype)  # (L,)
        pos = points.clamp(0.0, 1.0).unsqueeze(-2) * res.unsqueeze(-1)  # (P, L, 3)
        # floor, kept inside the grid so x = 1 uses the last cell with frac = 1
        base = torch.minimum(pos.detach().floor(), (res - 1).unsqueeze(-1))
        frac = pos - base
        w = torch.stack([1 - frac, frac], dim=-1)  # (P, L, 3, 2): factor of offset 0 / 1
        weights = w[..., 2, :, None, None] * w[..., 1, None, :, None] * w[..., 0, None, None, :]
        # Integer work in int32 when T <= 2^31: CPUs multiply int32 vectors natively (int64
        # products have no AVX2 instruction and run ~10x slower). Products wrap modulo 2^32
        # exactly like tiny-cuda-nn's uint32, so the primes enter as their int32 bit patterns
        # and the low log2(T) bits — all the mask keeps — are the same.
        small = self.log2_hashmap_size <= 31
        itype = torch.int32 if small else torch.int64
        primes = [pi - (1 << 32) if small and pi >= 1 << 31 else pi for pi in PRIMES]
        base_i = base.to(itype)
        ends = torch.stack([base_i, base_i + 1], dim=-1)  # (P, L, 3, 2) vertex coordinates
        nd = self.n_dense
        parts = []
        if nd:
            n1 = (self._res[:nd] + 1).to(itype).view(1, nd, 1, 1)
            e = ends[:, :nd]
            parts.append(e[:, :, 2, :, None, None] * (n1 * n1).unsqueeze(-1)
                         + e[:, :, 1, None, :, None] * n1.unsqueeze(-1)
                         + e[:, :, 0, None, None, :])
        if nd < self.n_levels:
            mask = self.table_size - 1
            e = ends[:, nd:]
            h = [(e[:, :, i] * primes[i]) & mask for i in range(3)]
            parts.append(
                h[2][..., :, None, None] ^ h[1][..., None, :, None] ^ h[0][..., None, None, :]
            )
        index = torch.cat(parts, dim=1) if len(parts) > 1 else parts[0]
        p = points.shape[0]
        index = index.reshape(p, self.n_levels, 8).long() + self._offsets.view(1, -1, 1)
        return index, weights.reshape(p, self.n_levels, 8)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        if points.shape[-1] != 3:
            raise ValueError(
                f"HashGrid: points must have shape (..., 3), got {tuple(points.shape)}"
            )
        lead = points.shape[:-1]
        x = points.reshape(-1, 3).to(self.params.dtype)
        if self.uses_fused(x):
            out = kernels.hash_encode_fused(x, self.params, self._res, self._offsets,
                                            self._dense, self.log2_hashmap_size)
            return out.reshape(*lead, self.out_dim)
        index, weights = self.corners(x)
        if self.implementation in ("scatter", "auto", "fused"):
            out = _HashGather.apply(self.params, index, weights, self.sparse_grad)
        elif self.implementation == "autograd":
            out = (weights.unsqueeze(-1) * self.params[index]).sum(dim=-2)
        else:
            p, n_levels = x.shape[0], self.n_levels
            out = nn.functional.embedding_bag(
                index.reshape(p * n_levels, 8), self.params,
                per_sample_weights=weights.reshape(p * n_levels, 8), mode="sum",
                sparse=self.sparse_grad,
            )
        return out.reshape(*lead, self.out_dim)

    def uses_fused(self, points: torch.Tensor) -> bool:
        """Whether :meth:`forward` on ``points`` runs the fused kernel: implementation ``auto``
        or ``fused``, CPU tensors of float32/64, no gradient asked for the points, dense table
        gradients, and the kernels available (:func:`nerf_edu.kernels.available`)."""
        return (self.implementation in ("auto", "fused") and not self.sparse_grad
                and not points.requires_grad and kernels.usable(points, self.params))

    # -- collisions ---------------------------------------------------------------------------

    @torch.no_grad()
    def count_collisions(
        self, points: torch.Tensor | None = None, max_vertices: int = 2**26
    ) -> list[dict[str, Any]]:
        """Hash collisions per level: how many distinct vertices share a table slot with an
        earlier one (every occupied slot's first vertex is not counted).

        Over every vertex of the grid (``points=None``; levels with more than ``max_vertices``
        vertices are reported with ``collisions=None``), or over the vertices touched by
        ``points`` (P, 3) — the ones a training batch actually reads. Per level: resolution,
        ``vertices`` V (distinct), ``slots`` T_l, ``used_slots`` U (distinct rows hit),
        ``collisions`` = V − U, and ``expected`` = V − T(1 − (1−1/T)^V) for a uniform hash.
        """
        out = []
        if points is not None:
            x = points.reshape(-1, 3).to(self.params.dtype)
            index, _ = self.corners(x)
            # the same floating-point path as corners(), so both see the same cells
            res = self._res.to(x.dtype)
            pos = x.clamp(0.0, 1.0).unsqueeze(-2) * res.unsqueeze(-1)
            base = torch.minimum(pos.floor(), (res - 1).unsqueeze(-1)).long()
            vertices = base.unsqueeze(-2) + corner_offsets()  # (P, L, 8, 3)
        for level, (n, size) in enumerate(zip(self.resolutions, self.level_sizes, strict=True)):
            dense = self.dense_levels[level]
            if points is None:
                n_vertices = (n + 1) ** 3
                if n_vertices > max_vertices:
                    out.append(dict(level=level, resolution=n, vertices=n_vertices, slots=size,
                                    used_slots=None, collisions=None, dense=dense,
                                    expected=expected_collisions(n_vertices, size)))
                    continue
                used = torch.zeros(size, dtype=torch.bool)
                chunk = max(1, 2**22 // ((n + 1) ** 2))
                for z0 in range(0, n + 1, chunk):
                    g = torch.arange(n + 1)
                    zz = torch.arange(z0, min(n + 1, z0 + chunk))
                    v = torch.stack(torch.meshgrid(g, g, zz, indexing="ij"), -1).reshape(-1, 3)
                    rows = dense_index(v, n) if dense else spatial_hash(v, self.log2_hashmap_size)
                    used[rows] = True
                used_slots = int(used.sum())
            else:
                # distinct vertices through one int64 key per vertex (a 1-D unique is a plain
                # sort; unique over rows of 3 is several times slower)
                v = vertices[:, level].reshape(-1, 3)
                key = v[:, 0] + (n + 1) * (v[:, 1] + (n + 1) * v[:, 2])
                n_vertices = int(torch.unique(key).numel())
                used_slots = int(torch.unique(index[:, level]).numel())
            out.append(dict(level=level, resolution=n, vertices=n_vertices, slots=size,
                            used_slots=used_slots, collisions=n_vertices - used_slots,
                            dense=dense, expected=0.0 if dense else
                            expected_collisions(n_vertices, size)))
        return out
