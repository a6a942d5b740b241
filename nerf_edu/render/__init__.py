"""Rendering: cameras and rays, samplers, compositing (Chapter 2), and what later chapters add.

The names other modules rely on (``book/architecture.md`` places them in the package):

- :mod:`~nerf_edu.render.rays`: :class:`Intrinsics`, :func:`pixel_rays`, :func:`ray_aabb`;
- :mod:`~nerf_edu.render.sampling`: :func:`stratified_samples`, :func:`deltas_from_t`;
- :mod:`~nerf_edu.render.composite`: :func:`composite` → :class:`CompositeResult`;
- :mod:`~nerf_edu.render.termination`: early ray termination (:func:`march`);
- :mod:`~nerf_edu.render.hierarchical`: inverse-CDF sampling (:func:`sample_pdf`, Chapter 4).

Other modules of this package add one import line each below.
"""

from nerf_edu.render.composite import (
    CompositeResult,
    alpha,
    composite,
    optical_depth,
    transmittance,
)
from nerf_edu.render.hierarchical import sample_pdf as sample_pdf
from nerf_edu.render.occupancy import *  # noqa: F403 - occupancy grid, packed samples (Ch. 6)
from nerf_edu.render.rays import Intrinsics, pixel_rays, ray_aabb
from nerf_edu.render.sampling import bin_edges, deltas_from_t, stratified_samples
from nerf_edu.render.termination import MarchResult, march, termination_error_bound, used_samples

__all__ = [
    "CompositeResult",
    "Intrinsics",
    "MarchResult",
    "alpha",
    "bin_edges",
    "composite",
    "deltas_from_t",
    "march",
    "optical_depth",
    "pixel_rays",
    "ray_aabb",
    "sample_pdf",
    "stratified_samples",
    "termination_error_bound",
    "transmittance",
    "used_samples",
]
