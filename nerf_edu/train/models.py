r"""The models the trainer builds: one small :class:`ModelSpec` per ``--model`` (:data:`REGISTRY`).

The loop in :func:`nerf_edu.train.train` does not know which model it trains; it asks the spec
of ``config.model`` for the four things that differ between them:

=================  =====================================  ==========================================
                   ``nerf`` (Chapter 3–4)                  ``ngp`` / ``voxel`` (Chapter 5–6)
=================  =====================================  ==========================================
``build``          coarse and fine :class:`NeRFField`      an :class:`NGPField` or
                                                          :class:`VoxelField` and an
                                                          :class:`OccupancyGrid`
``optimizer``      Adam(lr)                               Adam(param_groups, betas=(0.9, 0.99),
                                                          eps=1e-15) (instant-ngp)
``before_step``    nothing                                every ``grid_every`` steps:
                                                          ``grid.update`` (σΔt, decayed max)
``render_batch``   stratified + hierarchical samples,     march through occupied cells, terminate
                   :func:`render_rays`                    early (ε), composite packed samples
                                                          (:func:`render_packed`)
=================  =====================================  ==========================================

and ``render_image`` for evaluation. Everything a model owns lives in its ``fields`` dict
(``{"coarse", "fine"}`` or ``{"field", "grid"}``), so checkpoints save every entry's
``state_dict()`` — the occupancy grid's buffers included — and ``--resume`` continues bit for bit.

Step size of the grid models: a fixed :math:`\Delta t` = diagonal of the base box / 256, the
base box being the scene box shrunk ``aabb_scale`` times (instant-ngp's unit cube). That is
instant-ngp's :math:`\sqrt3/1024` (1024 steps along the unit cube's diagonal) made 4× coarser
for the CPU. It does not grow with ``aabb_scale``: the fox's rays cross more steps, mostly in
empty, skipped cells (instant-ngp also grows its step with distance when aabb_scale > 1, its
cone tracing, which is not done here). ``step_size`` sets it explicitly.

>>> from nerf_edu.train import TrainConfig
>>> cfg = TrainConfig(model="voxel", field={"encoding": {"resolution": 8}})
>>> fields = REGISTRY["voxel"].build(cfg, torch.tensor([[-1.0] * 3, [1.0] * 3]))
>>> sorted(fields), fields["field"].encoding.resolution, fields["grid"].resolution
(['field', 'grid'], 8, 32)
>>> round(step_size(cfg, torch.tensor([[-1.0] * 3, [1.0] * 3])), 5)   # 2·√3 / 256
0.01353
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from nerf_edu.train.config import TrainConfig
from nerf_edu.train.rendering import render_image, render_rays

__all__ = ["REGISTRY", "BatchRender", "GridModel", "ModelSpec", "NeRFModel", "model_spec",
           "skipped_fraction", "step_size"]


class BatchRender(NamedTuple):
    """What a model's ``render_batch`` gives the loop."""

    #: (R, 3) colours, each compared with the targets (NeRF: coarse and fine)
    predictions: tuple[Tensor, ...]
    samples: int  #: field evaluations of the batch (density-only ones included)
    samples_evaluated: int  #: full (σ, c) evaluations with gradients
    samples_dense: int  #: what the same sampling without any skipping would evaluate


class ModelSpec:
    """How the trainer builds, optimises and renders one kind of model (see the module
    docstring); subclasses fill in each method. Specs hold no state: everything learned is in
    the ``fields`` dict they build."""

    name: str = ""

    def build(self, config: TrainConfig, aabb: Tensor, aabb_scale: float = 1.0) -> dict:
        raise NotImplementedError

    def optimizer(self, config: TrainConfig, fields: dict) -> torch.optim.Optimizer:
        raise NotImplementedError

    def before_step(self, config: TrainConfig, fields: dict, step: int,
                    generator: torch.Generator) -> None:
        """Work done before step ``step``'s batch (nothing by default)."""

    def render_batch(self, config: TrainConfig, fields: dict, origins: Tensor,
                     directions: Tensor, near: Tensor, far: Tensor, *,
                     background: Tensor, generator: torch.Generator) -> BatchRender:
        raise NotImplementedError

    def render_image(self, config: TrainConfig, fields: dict, origins: Tensor,
                     directions: Tensor, aabb: Tensor, *, background: Tensor | None) -> dict:
        """Deterministic render of (H, W, 3) rays: ``{"rgb": (H, W, 3), "samples",
        "samples_evaluated", "samples_dense"}``."""
        raise NotImplementedError

    def log_stats(self, config: TrainConfig, fields: dict) -> dict:
        """Extra numbers for the evaluation record (none by default)."""
        return {}


class NeRFModel(ModelSpec):
    """NeRF's coarse and fine MLPs with hierarchical sampling (Chapters 3–4)."""

    name = "nerf"

    def build(self, config: TrainConfig, aabb: Tensor, aabb_scale: float = 1.0) -> dict:
        from nerf_edu.fields import NeRFField

        spec = config.field_config(aabb.tolist())
        return {"coarse": NeRFField.from_config(spec),
                "fine": NeRFField.from_config(spec) if config.n_fine else None}

    def optimizer(self, config: TrainConfig, fields: dict) -> torch.optim.Optimizer:
        params = [p for f in fields.values() if f is not None for p in f.parameters()]
        return torch.optim.Adam(params, lr=config.lr)

    def render_batch(self, config, fields, origins, directions, near, far, *, background,
                     generator) -> BatchRender:
        out = render_rays(fields["coarse"], fields["fine"], origins, directions, near, far,
                          n_coarse=config.n_coarse, n_fine=config.n_fine,
                          background=background, train=True, generator=generator)
        preds = (out.coarse.rgb,) if out.fine is None else (out.coarse.rgb, out.fine.rgb)
        return BatchRender(preds, out.samples, out.samples, out.samples)

    def render_image(self, config, fields, origins, directions, aabb, *, background) -> dict:
        out = render_image(fields["coarse"], fields["fine"], origins, directions, aabb,
                           n_coarse=config.n_coarse, n_fine=config.n_fine,
                           background=background, near_min=config.near_min,
                           chunk=config.chunk_rays)
        rays = origins[..., 0].numel()
        n = rays * (config.n_coarse + (config.n_coarse + config.n_fine if config.n_fine else 0))
        return {"rgb": out["rgb"], "samples": n, "samples_evaluated": n, "samples_dense": n}


def step_size(config: TrainConfig, aabb: Tensor, aabb_scale: float = 1.0) -> float:
    r"""The grid models' marching step :math:`\Delta t`: ``config.step_size``, or the base box's
    diagonal / 256 (the base box is ``aabb`` shrunk ``aabb_scale`` times; see the module
    docstring)."""
    if config.step_size is not None:
        return float(config.step_size)
    return float((aabb[1] - aabb[0]).norm()) / aabb_scale / 256


class GridModel(ModelSpec):
    """A grid-encoded field (:class:`NGPField` or :class:`VoxelField`) rendered with the
    occupancy grid and early termination of Chapter 6 (each switchable: ``occupancy``,
    ``epsilon``)."""

    def __init__(self, name: str, field_class: str) -> None:
        self.name, self.field_class = name, field_class

    def build(self, config: TrainConfig, aabb: Tensor, aabb_scale: float = 1.0) -> dict:
        """The field and the occupancy grid. The grid is built even with ``occupancy`` off
        (then never updated nor used to skip): its base cascade defines the scene's unit box,
        hence the step size, so switching the skip off changes nothing else."""
        from nerf_edu import fields as nerf_fields
        from nerf_edu.render.occupancy import OccupancyGrid

        cls = getattr(nerf_fields, self.field_class)
        return {"field": cls.from_config(config.field_config(aabb.tolist())),
                "grid": OccupancyGrid.for_scene(aabb, aabb_scale,
                                                resolution=config.grid_resolution)}

    def optimizer(self, config: TrainConfig, fields: dict) -> torch.optim.Optimizer:
        return torch.optim.Adam(fields["field"].param_groups(config.lr), betas=(0.9, 0.99),
                                eps=1e-15)

    @staticmethod
    def step_size(config: TrainConfig, fields: dict) -> float:
        """:func:`step_size` of the scene: its base box is the grid's first cascade."""
        grid = fields["grid"]
        return step_size(config, torch.stack([grid.lo[0], grid.hi[0]]).cpu())

    @staticmethod
    def samples_cap(config: TrainConfig, fields: dict) -> int | None:
        """:meth:`TrainConfig.samples_cap` of the scene (cascades beyond the first: its
        aabb_scale is above 1)."""
        return config.samples_cap(2.0 ** (fields["grid"].n_cascades - 1))

    @staticmethod
    def skip_grid(config: TrainConfig, fields: dict):
        """The occupancy grid to march through, or None when the skip is switched off."""
        return fields["grid"] if config.occupancy else None

    def before_step(self, config, fields, step, generator) -> None:
        if config.occupancy and (step - 1) % config.grid_every == 0:
            fields["grid"].update(step, fields["field"].density, self.step_size(config, fields),
                                  generator=generator)

    def render_batch(self, config, fields, origins, directions, near, far, *, background,
                     generator) -> BatchRender:
        from nerf_edu.render.occupancy import render_packed

        field = fields["field"]
        out = render_packed(field, origins, directions, near, far,
                            step_size=self.step_size(config, fields),
                            grid=self.skip_grid(config, fields), epsilon=config.epsilon,
                            density_fn=field.density, background=background,
                            max_samples=self.samples_cap(config, fields), generator=generator)
        return BatchRender((out.rgb,), out.samples_evaluated + out.samples_density,
                           out.samples_evaluated, out.samples_dense)

    @torch.no_grad()
    def render_image(self, config, fields, origins, directions, aabb, *, background) -> dict:
        from nerf_edu.render.occupancy import render_packed_image

        field = fields["field"]
        out = render_packed_image(field, origins, directions, aabb,
                                  step_size=self.step_size(config, fields),
                                  grid=self.skip_grid(config, fields), epsilon=config.epsilon,
                                  density_fn=field.density, background=background,
                                  near_min=config.near_min, chunk=config.chunk_rays,
                                  max_samples=self.samples_cap(config, fields))
        return {"rgb": out.rgb, "samples": out.samples,
                "samples_evaluated": out.samples_evaluated, "samples_dense": out.samples_dense}

    def log_stats(self, config: TrainConfig, fields: dict) -> dict:
        grid = self.skip_grid(config, fields)
        return {"fraction_occupied": 1.0 if grid is None else grid.fraction_occupied()}


#: ``--model`` name → its spec (the names are :data:`nerf_edu.train.config.MODELS`).
REGISTRY: dict[str, ModelSpec] = {
    "nerf": NeRFModel(),
    "ngp": GridModel("ngp", "NGPField"),
    "voxel": GridModel("voxel", "VoxelField"),
}


def check_model(config: TrainConfig) -> None:
    """Build ``config``'s model on PyTorch's meta device (shapes only, no memory, no data), so
    that a field config the field rejects is reported, as the ``field`` option, before anything
    is loaded: a ValueError ``field: ...``. A computation the meta device cannot do ends the
    check (the real build checks the rest). The trainer calls it where training starts; the
    config itself never builds a model (``config`` is below ``models``)."""
    box = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])
    try:
        with torch.device("meta"):
            model_spec(config.model).build(config, box, 1.0)
    except (ValueError, TypeError) as err:
        raise ValueError(f"field: {err}; correct the field config") from None
    except (RuntimeError, NotImplementedError):
        pass


def model_spec(name: str) -> ModelSpec:
    """The spec of ``--model name`` (a ValueError naming the choices otherwise)."""
    try:
        return REGISTRY[name]
    except KeyError:
        raise ValueError(f"model: '{name}' is not available in this trainer; use one of "
                         f"{', '.join(REGISTRY)}") from None


def skipped_fraction(evaluated: int, dense: int) -> float:
    r""":math:`1 - S_\text{evaluated} / S_\text{dense}`: the share of the fixed-step samples that
    the occupancy grid and early termination left out (0 when nothing is skipped).

    >>> skipped_fraction(25, 100), skipped_fraction(7, 7), skipped_fraction(0, 0)
    (0.75, 0.0, 0.0)
    """
    return 0.0 if dense <= 0 else 1.0 - evaluated / dense

