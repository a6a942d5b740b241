"""The trainer's configuration: a plain dataclass that prints, saves to JSON and loads back.

>>> cfg = TrainConfig(steps=200, n_fine=0)
>>> TrainConfig.from_json(cfg.to_json()) == cfg
True
>>> cfg.field_config()["mlp"]["width"]
64
>>> TrainConfig(model="ngp").field["encoding"]["log2_hashmap_size"]   # stored in config.json
17
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Any

from nerf_edu.run.config import (
    RunConfig,
    check_positive_ints,
    check_positive_numbers,
    check_scene_size,
)

__all__ = ["GRID_FIELDS", "MODELS", "TrainConfig", "merge_field_config"]

#: Models the trainer can build (their specs: nerf_edu.train.models.REGISTRY).
MODELS = ("nerf", "ngp", "voxel")
#: The grid models' fields at CPU size: instant-ngp's network (SH degree 4, density MLP 64×1,
#: colour MLP 64×2; nerf_edu.fields.ngp.DEFAULT_NGP_CONFIG) on a smaller encoding than its
#: 16 levels × 2^19 (8 levels × 2^17, N 16..273) or on a 64³ × 4 dense grid.
GRID_FIELDS: dict[str, dict] = {
    "ngp": {"encoding": {"otype": "HashGrid", "n_levels": 8, "n_features_per_level": 2,
                         "log2_hashmap_size": 17, "base_resolution": 16,
                         "per_level_scale": 1.5}},
    "voxel": {"encoding": {"otype": "VoxelGrid", "resolution": 64, "n_features": 4}},
}


def merge_field_config(base: dict, override: dict | None) -> dict:
    """``override``'s entries over ``base``'s; a nested dict with the same (or no) ``otype``
    is merged one level deep, so ``{"encoding": {"log2_hashmap_size": 14}}`` changes one size.

    >>> merge_field_config({"encoding": {"otype": "HashGrid", "n_levels": 8}, "x": 1},
    ...                    {"encoding": {"n_levels": 4}})
    {'encoding': {'otype': 'HashGrid', 'n_levels': 4}, 'x': 1}
    """
    out = copy.deepcopy(base)
    for key, value in (override or {}).items():
        old = out.get(key)
        if (isinstance(old, dict) and isinstance(value, dict)
                and value.get("otype", old.get("otype")) == old.get("otype")):
            out[key] = {**old, **value}
        else:
            out[key] = copy.deepcopy(value)
    return out


@dataclass
class TrainConfig(RunConfig):
    """Everything that defines a training run (defaults: a CPU-sized NeRF on the built-in
    ``shapes`` scene at 64 px; about 0.1 s per step on one loaded CPU core). The options every
    run has (data, model, field, steps, batch_rays, lr, seed, device, eval_every, checkpoints)
    come from :class:`~nerf_edu.run.config.RunConfig`; ``data`` is a transforms.json folder, or
    None for the built-in ``scene``."""

    scene: str = "shapes"
    scene_size: int = 64
    downscale: float = 1.0
    background: str = "white"
    strict: bool = False
    # model: nerf | ngp | voxel. nerf: NeRFField sized by width..sh_degree, `field` overriding
    # them; ngp / voxel: `field` is the NGPField / VoxelField config dict, completed from
    # GRID_FIELDS and DEFAULT_NGP_CONFIG on construction (so config.json rebuilds the model)
    model: str = "nerf"
    width: int = 64
    depth: int = 4
    n_frequencies: int = 6
    sh_degree: int = 3
    # rendering: coarse samples per ray, fine samples (0 = coarse only)
    n_coarse: int = 16
    n_fine: int = 32
    near_min: float = 0.05
    # rendering of the grid models (nerf_edu.train.models): fixed step (None = base box
    # diagonal / 256), occupancy grid of grid_resolution^3 cells per cascade updated every
    # grid_every steps (switch: occupancy), early termination below T = epsilon (0 = off)
    step_size: float | None = None
    # max_samples_per_ray: a ray that keeps more samples after the occupancy grid keeps every
    # k-th, k steps wide (nerf_edu.render.occupancy.march_rays); None = auto: 128 on a capture
    # with aabb_scale > 1 (before the grid prunes, the fox's rays cross ~580 steps), else off;
    # 0 = off
    max_samples_per_ray: int | None = None
    occupancy: bool = True
    grid_resolution: int = 32
    grid_every: int = 16
    epsilon: float = 0.0
    # train on a random background colour per ray (needs RGBA images); None = on for ngp /
    # voxel when the images have alpha (instant-ngp), off for nerf
    random_background: bool | None = None
    # optimisation. batch_samples: a budget of field evaluations per step instead of a fixed
    # ray count — each step takes batch_samples / (samples per ray of the last step) rays, so
    # the batch grows as the occupancy grid prunes (instant-ngp's target batch size); None =
    # auto: 2^16 for ngp / voxel on a capture with aabb_scale > 1, else off; 0 = off (a fixed
    # batch_rays, which is also the first step's batch). max_seconds (RunConfig): a time budget
    steps: int = 500
    batch_samples: int | None = None
    lr: float = 5e-3
    lr_final: float = 5e-4
    # evaluation, checkpoints, renders
    eval_views: int = 2
    # periodic evaluations render each held-out view at a pixel stride that keeps at most
    # eval_pixels pixels (the final one, `nerf-edu eval` and `render` use every pixel)
    eval_pixels: int = 16384
    chunk_rays: int = 4096

    def __post_init__(self) -> None:
        if self.model in GRID_FIELDS and (self.field is None or isinstance(self.field, dict)):
            from nerf_edu.fields.ngp import DEFAULT_NGP_CONFIG

            base = merge_field_config(DEFAULT_NGP_CONFIG, GRID_FIELDS[self.model])
            base.pop("aabb")  # set from the dataset when the field is built
            self.field = merge_field_config(base, self.field)
        self.validate()

    def validate(self) -> None:
        """Raise one ValueError naming the option and the fix for an unusable value."""
        self.check_run_options()
        check_positive_ints(self, ("width", "depth", "n_coarse", "eval_views", "chunk_rays",
                                   "grid_resolution", "grid_every", "eval_pixels"))
        if self.batch_samples is not None and (
            isinstance(self.batch_samples, bool) or not isinstance(self.batch_samples, int)
            or self.batch_samples < 0
        ):
            raise ValueError(f"batch_samples: must be an integer >= 0 (0 = a fixed batch_rays, "
                             f"null = auto), got {self.batch_samples!r}; use e.g. 65536")
        if self.max_samples_per_ray is not None and (
            isinstance(self.max_samples_per_ray, bool)
            or not isinstance(self.max_samples_per_ray, int) or self.max_samples_per_ray < 0
        ):
            raise ValueError(f"max_samples_per_ray: must be an integer >= 0 (0 = no cap, null "
                             f"= auto), got {self.max_samples_per_ray!r}; use e.g. 128")
        check_scene_size("scene_size", self.scene_size)
        for name in ("n_fine", "n_frequencies", "sh_degree"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"{name}: must be an integer >= 0, got {value!r}; use 0 or "
                                 "more")
        check_positive_numbers(self, ("near_min",))
        if self.step_size is not None and (
            isinstance(self.step_size, bool) or not isinstance(self.step_size, (int, float))
            or not (math.isfinite(self.step_size) and self.step_size > 0)
        ):
            raise ValueError(f"step_size: must be a positive number (or None for the box "
                             f"diagonal / 256), got {self.step_size!r}; use a finite number > 0")
        if isinstance(self.epsilon, bool) or not isinstance(self.epsilon, (int, float)) or not (
            0 <= self.epsilon < 1
        ):
            raise ValueError(f"epsilon: must be in [0, 1) (0 = no early termination), got "
                             f"{self.epsilon!r}; use e.g. 1e-4 (instant-ngp's)")
        if self.random_background is not None and not isinstance(self.random_background, bool):
            raise ValueError(f"random_background: must be true, false or null, got "
                             f"{self.random_background!r}; use one of those")
        if not isinstance(self.occupancy, bool):
            raise ValueError(f"occupancy: must be true or false, got {self.occupancy!r}; use "
                             "one of those")
        if self.model in GRID_FIELDS and not isinstance(self.field.get("encoding"), dict):
            raise ValueError(f"field: the {self.model} field needs an 'encoding' object; write "
                             f"one, e.g. {GRID_FIELDS[self.model]['encoding']}")
        if isinstance(self.downscale, bool) or not (
            isinstance(self.downscale, (int, float)) and self.downscale >= 1
            and math.isfinite(self.downscale)
        ):
            raise ValueError(f"downscale: must be a number >= 1, got {self.downscale!r}; use "
                             "1 (full size), 2, 4, ...")
        from nerf_edu.data.scenes import SCENES
        from nerf_edu.data.transforms import background_colour

        background_colour(self.background)  # 'white', 'black' or (r, g, b), or a ValueError

        if self.data is None and self.scene not in SCENES:
            raise ValueError(
                f"scene: unknown name '{self.scene}'; use one of {', '.join(sorted(SCENES))} "
                "(or pass --data DIR)"
            )
        if self.model not in MODELS:
            raise ValueError(
                f"model: '{self.model}' is not available in this trainer; use one of "
                f"{', '.join(MODELS)}"
            )
        if self.n_fine and self.n_coarse < 3:
            raise ValueError("n_coarse: hierarchical sampling needs n_coarse >= 3; raise it, or "
                             "set n_fine to 0")
        if not 0 <= self.sh_degree <= 4:
            raise ValueError(f"sh_degree: must be in 0..4, got {self.sh_degree}; use one of those")

    # -- the model this config describes -------------------------------------------------
    def field_config(self, aabb: Any = None) -> dict:
        """The tiny-cuda-nn-style dict of the model's field: for ``nerf``
        :class:`nerf_edu.fields.NeRFField`'s (``field`` overrides the size options; ``aabb``
        maps the scene box to [-1, 1]^3), for ``ngp`` / ``voxel`` ``field`` itself (``aabb``
        maps the box to [0, 1]^3)."""
        if self.model in GRID_FIELDS:
            cfg = copy.deepcopy(self.field)
            if aabb is not None:
                cfg["aabb"] = [list(map(float, corner)) for corner in aabb]
            return cfg
        cfg = {
            "pos_encoding": {"otype": "Frequency", "n_frequencies": self.n_frequencies},
            "dir_encoding": (
                {"otype": "SphericalHarmonics", "degree": self.sh_degree}
                if self.sh_degree
                else None
            ),
            "mlp": {"width": self.width, "depth": self.depth,
                    "skips": [self.depth // 2] if self.depth >= 4 else [],
                    "density_activation": "softplus"},
        }
        cfg.update(self.field or {})
        if aabb is not None:
            cfg["aabb"] = [list(map(float, corner)) for corner in aabb]
        return cfg

    @property
    def samples_per_ray(self) -> int:
        """Points composited in the final image of each ray (coarse + fine)."""
        return self.n_coarse + self.n_fine

    def samples_budget(self, aabb_scale: float = 1.0) -> int:
        """Field evaluations per step that size the batch (0: a fixed ``batch_rays``):
        ``batch_samples``, or when it is None 2^16 for the grid models on a scene with
        ``aabb_scale`` > 1 (rays that cross cascades of mostly empty space, whose samples per
        ray fall tenfold as the occupancy grid prunes), else 0."""
        if self.batch_samples is not None:
            return self.batch_samples
        return 2**16 if self.model in GRID_FIELDS and aabb_scale > 1 else 0

    def samples_cap(self, aabb_scale: float = 1.0) -> int | None:
        """The grid models' cap on samples per ray (None: no cap): ``max_samples_per_ray``
        (0: none), or when it is None 128 on a scene with ``aabb_scale`` > 1, else none."""
        cap = self.max_samples_per_ray
        if cap is None:
            cap = 128 if aabb_scale > 1 else 0
        return cap or None

    @property
    def method(self) -> str:
        if self.model in GRID_FIELDS:
            enc = self.field["encoding"]
            name = (f"ngp hash L={enc.get('n_levels')} T=2^{enc.get('log2_hashmap_size')}"
                    if enc.get("otype") == "HashGrid" else
                    f"voxel {enc.get('resolution')}^3" if enc.get("otype") == "VoxelGrid" else
                    f"{self.model} {enc.get('otype')}")
            skips = [f"occupancy {self.grid_resolution}^3"] if self.occupancy else []
            skips += [f"eps {self.epsilon:g}"] if self.epsilon else []
            return f"{name} ({', '.join(skips) or 'no skip'})"
        if self.n_fine:
            return f"{self.model} coarse {self.n_coarse} + fine {self.n_fine}"
        return f"{self.model} coarse-only {self.n_coarse}"

    def __str__(self) -> str:
        return "TrainConfig(" + ", ".join(
            f"{k}={v!r}" for k, v in self.to_dict().items() if v not in (None, {}, [])
        ) + ")"
