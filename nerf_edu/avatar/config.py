"""What defines an avatar run: :class:`AvatarConfig`, printed, saved as ``RUN/config.json`` and
read back on ``--resume``."""

from __future__ import annotations

from dataclasses import dataclass

from nerf_edu.avatar.bvh import BVH_BACKENDS
from nerf_edu.avatar.deform import DEFORMATIONS, INSTA_DISTANCE_THRESHOLD_M
from nerf_edu.avatar.field import CONDITIONING
from nerf_edu.run.config import (
    RunConfig,
    check_positive_ints,
    check_positive_numbers,
    check_scene_size,
)
from nerf_edu.run.result import RunError

__all__ = ["AVATAR_MODELS", "DATA_SECONDS", "RESUMABLE", "AvatarConfig", "AvatarError"]

#: The time budget of ``nerf-edu train --data DIR`` (a capture of the user's own) when neither
#: ``--steps`` nor ``--max-seconds`` is given: eight minutes of steps and periodic evaluations,
#: then the evaluation of every test frame. A fixed step count is tuned to one scene; how many
#: steps a capture needs depends on its frames, its size and the machine, the minutes a user
#: can wait do not.
DATA_SECONDS = 480.0

#: ``avatar``: INSTA's deformed field; ``static``: a NeRF on world points, no expression.
AVATAR_MODELS = ("avatar", "static")
#: Options that may change when a run is resumed: bookkeeping, the optimisation's batch and
#: learning rate (what a NaN or out-of-memory stop asks to lower), and how per-frame data is
#: kept; not the model or what a step samples.
RESUMABLE = {"steps", "max_seconds", "device", "eval_every", "eval_frames", "checkpoint_every",
             "keep_checkpoints", "workers", "lr", "batch_rays", "cache_mb", "nearest"}


class AvatarError(RunError):
    """A run cannot start or continue as asked; the message says what to change."""


@dataclass
class AvatarConfig(RunConfig):
    """Everything that defines an avatar run. The defaults are the main job (`nerf-edu train`):
    the built-in head at 128 px, 100 frames, of which the last tenth are the test split.

    Sampling: each step draws ``batch_rays`` rays from ``frames_per_step`` random training
    frames, ``n_samples`` stratified samples per ray between where it enters and leaves the
    mesh's band; those farther than ``threshold`` metres from the frame's mesh are skipped.
    Per-frame data (nearest-triangle tree, voxel band of side ``band_cell`` metres) is built on
    first use and kept within ``cache_mb`` megabytes; ``workers`` threads read frame files in
    the background; ``nearest`` picks the nearest-triangle index (``auto``: Warp on CUDA when
    installed, else libigl). ``deformation`` maps the avatar's samples into the canonical space
    (:data:`~nerf_edu.avatar.deform.DEFORMATIONS`): ``affine``, through the nearest triangle's
    affine frame, or ``insta``, INSTA's blend of the similarity frames of the nearest triangle
    and its neighbours. ``eval_frames``: test frames scored at each periodic evaluation
    (evenly spaced; 0 = all); the final evaluation scores them all. The options every run has
    (data — an INSTA folder, None for the built-in head —, model, field, steps, lr, seed,
    device, checkpoints) come from :class:`~nerf_edu.run.config.RunConfig`.
    """

    scene_size: int = 128
    scene_frames: int = 100
    scene_test: int | None = None
    model: str = "avatar"
    expression: str = "mouth"
    n_samples: int = 32
    threshold: float = INSTA_DISTANCE_THRESHOLD_M
    train_frames: int | None = None
    batch_rays: int = 2048
    frames_per_step: int = 8
    huber_delta: float = 0.1
    mask_weight: float = 0.1
    random_background: bool = True
    jitter: bool = True
    eval_every: int = 250
    eval_frames: int = 4
    checkpoint_every: int = 250
    workers: int = 1
    band_cell: float = 0.01
    occlusion: bool = True
    cache_mb: float = 4096.0
    nearest: str = "auto"
    deformation: str = "affine"

    def __post_init__(self) -> None:
        for name in ("eval_frames", "workers"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                what = ("0 = every test frame" if name == "eval_frames"
                        else "0 = no background reads")
                raise ValueError(f"{name}: must be an integer >= 0 ({what}), got {value!r}; use "
                                 "0 or more")
        for name in ("train_frames", "scene_test"):
            if getattr(self, name) is not None:
                check_positive_ints(self, (name,))
        self.check_run_options()
        check_positive_ints(self, ("scene_frames", "n_samples", "frames_per_step"))
        check_scene_size("scene_size", self.scene_size)
        check_positive_numbers(self, ("threshold", "huber_delta", "band_cell",
                                      "cache_mb"))
        if self.model not in AVATAR_MODELS:
            raise ValueError(f"model: must be one of {AVATAR_MODELS}, got {self.model!r}; use "
                             "one of those")
        if self.expression not in CONDITIONING:
            raise ValueError(f"expression: must be one of {CONDITIONING}, got "
                             f"{self.expression!r}; use one of those")
        if self.nearest not in ("auto", *BVH_BACKENDS):
            raise ValueError(f"nearest: must be 'auto' or one of {BVH_BACKENDS}, got "
                             f"{self.nearest!r}; use one of those")
        if self.deformation not in DEFORMATIONS:
            raise ValueError(f"deformation: must be one of {DEFORMATIONS}, got "
                             f"{self.deformation!r}; use one of those")
        if self.scene_frames < self.n_scene_test + 3:
            raise ValueError(f"scene_frames: needs at least scene_test + 3 = "
                             f"{self.n_scene_test + 3} frames (train, val, test); raise it")

    @property
    def n_scene_test(self) -> int:
        """Test frames of the built-in head: ``scene_test``, by default a tenth of the frames
        (at least 2), the last ones of the sequence."""
        return self.scene_test if self.scene_test is not None else max(2, self.scene_frames // 10)

    @property
    def method(self) -> str:
        if self.model == "static":
            return "static NeRF"
        return f"avatar (expression {self.expression})"
