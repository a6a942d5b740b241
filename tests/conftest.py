"""Shared test configuration: hypothesis profiles and the path to ../shared/data."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

# No deadlines: these machines are shared and noisy, and timing belongs in benchmarks.
settings.register_profile(
    "default", max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
settings.register_profile(
    "thorough", max_examples=1000, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))

ROOT = Path(__file__).resolve().parents[1]

#: A hash-grid field small enough for a trainer test to run in seconds (4 levels, T = 2^12,
#: 32-wide MLPs); the grid-model tests of the trainer share it.
SMALL_HASH = {"encoding": {"otype": "HashGrid", "n_levels": 4, "n_features_per_level": 2,
                           "log2_hashmap_size": 12, "base_resolution": 8,
                           "per_level_scale": 2.0},
              "density_mlp": {"width": 32, "depth": 1}, "color_mlp": {"width": 32, "depth": 1}}
SHARED_DATA = Path(os.environ.get("NERF_EDU_SHARED_DATA", ROOT.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """``../shared/data`` (real reference data that is never copied into the project); tests
    that use it are skipped when it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"reference data not found at {SHARED_DATA}")
    return SHARED_DATA


@pytest.fixture(scope="module", params=["fused", "reference"])
def kernel_path(request):
    """Run a module's tests twice: with the fused CPU kernels of :mod:`nerf_edu.kernels`
    (skipped where they cannot be built) and with the pure-torch reference they replace
    (``kernels.available`` patched to False, as on a machine without a compiler)."""
    from nerf_edu import kernels

    if request.param == "fused":
        if not kernels.available():
            pytest.skip(f"fused kernels unavailable: {kernels.reason()}")
        yield "fused"
        return
    saved = kernels.available
    kernels.available = lambda: False
    try:
        yield "reference"
    finally:
        kernels.available = saved
