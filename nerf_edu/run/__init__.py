"""The run layer both trainers stand on (``nerf_edu.train`` for NeRF / NGP / voxel fields,
``nerf_edu.avatar`` for head avatars): a run folder and its lock, checkpoints with checksums,
resuming bit for bit, a step that refuses NaN and retries out of memory, the learning-rate
schedule, the device, the metrics, and the configuration's JSON round trip and checks.
Nothing here knows a model.

- :mod:`~nerf_edu.run.config`: :class:`JsonConfig` and the option checks;
- :mod:`~nerf_edu.run.checkpoint`: atomic, checksummed checkpoints;
- :mod:`~nerf_edu.run.runs`: run folders, resume, restore, the guarded step;
- :mod:`~nerf_edu.run.schedule`: the learning-rate decay (over steps, or over a time budget);
- :mod:`~nerf_edu.run.device`: ``--device auto | cpu | cuda``;
- :mod:`~nerf_edu.run.metrics`: PSNR and SSIM.
"""
