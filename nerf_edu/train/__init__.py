"""Training radiance fields (``--model nerf | ngp | voxel``): config, model registry, loop,
checkpoints, metrics, evaluation, rendering out.

>>> from nerf_edu.train import TrainConfig, train
>>> result = train(TrainConfig(scene="sphere", scene_size=16, steps=4, eval_every=4,
...                            batch_rays=64, width=16, n_coarse=8, n_fine=8),
...                show_progress=False)
>>> [sorted(k for k in result.final if k in {"psnr", "ssim", "step"})]
[['psnr', 'ssim', 'step']]
"""

from nerf_edu.run.checkpoint import (
    CheckpointError,
    latest_checkpoint,
    load_checkpoint,
    save_checkpoint,
)
from nerf_edu.run.metrics import mse_to_psnr, psnr, ssim
from nerf_edu.train.config import MODELS, TrainConfig
from nerf_edu.train.models import REGISTRY, ModelSpec, model_spec
from nerf_edu.train.nerf_step import nerf_training_step
from nerf_edu.train.rendering import RayRender, ray_bounds, render_image, render_rays
from nerf_edu.train.trainer import (
    Step,
    TrainError,
    Training,
    TrainResult,
    build_fields,
    evaluate,
    evaluate_run,
    learning_rate,
    load_dataset,
    load_run,
    render_run,
    resolve_device,
    train,
)

__all__ = [
    "MODELS",
    "REGISTRY",
    "CheckpointError",
    "ModelSpec",
    "RayRender",
    "Step",
    "TrainConfig",
    "TrainError",
    "TrainResult",
    "Training",
    "build_fields",
    "evaluate",
    "evaluate_run",
    "latest_checkpoint",
    "learning_rate",
    "load_checkpoint",
    "load_dataset",
    "load_run",
    "model_spec",
    "mse_to_psnr",
    "nerf_training_step",
    "psnr",
    "ray_bounds",
    "render_image",
    "render_rays",
    "render_run",
    "resolve_device",
    "save_checkpoint",
    "ssim",
    "train",
]
