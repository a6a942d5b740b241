"""A reader's own capture turned into a dataset (``nerf-edu poses``): camera poses by structure
from motion (COLMAP through pycolmap, the ``capture`` extra), written as a ``transforms.json``
in instant-ngp's form that ``nerf-edu train --data DIR`` reads.

- :mod:`~nerf_edu.capture.frames` — the photos copied, or the sharpest frames of a video;
- :mod:`~nerf_edu.capture.poses` — features, matching, mapping, the scene's frame, the file;
- :mod:`~nerf_edu.capture.plot` — the cameras around the sparse points (``cameras.png``);
- :mod:`~nerf_edu.capture.synthetic` — a rendered capture whose poses are known.

pycolmap is imported only when poses are estimated, so this package imports without it.

>>> from nerf_edu.capture import estimate_poses, align_poses, rotation_errors_deg
"""

from nerf_edu.capture.frames import PosesError, sharpness
from nerf_edu.capture.poses import (
    PosesResult,
    align_poses,
    apply_similarity,
    estimate_poses,
    read_ply_points,
    rotation_errors_deg,
)

__all__ = ["PosesError", "PosesResult", "align_poses", "apply_similarity", "estimate_poses",
           "read_ply_points", "rotation_errors_deg", "sharpness"]
