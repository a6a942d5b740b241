"""The fitting loop of the grid benchmarks (nerf_edu.bench.grids): one field, or several
interleaved one step at a time so that their time ratios are measured under the same load."""

from __future__ import annotations

import pytest

from nerf_edu.bench.grids import build_model, fit_field, fit_interleaved
from nerf_edu.train import TrainConfig, load_dataset

VOXEL = {"encoding": {"otype": "VoxelGrid", "resolution": 8, "n_features": 4}}
HASH = {"encoding": {"otype": "HashGrid", "n_levels": 4, "n_features_per_level": 2,
                     "log2_hashmap_size": 10, "base_resolution": 4, "per_level_scale": 1.5}}
SAME = ("method", "steps", "psnr", "loss", "samples", "params")


@pytest.fixture(scope="module")
def data():
    return load_dataset(TrainConfig(scene="sphere", scene_size=12))


def _kw(name):
    return dict(steps=6, method=name, batch_rays=64, eval_every=3)


def test_one_job_interleaved_is_fit_field(data):
    alone = fit_field(build_model("voxel", VOXEL, data.aabb), data, **_kw("voxel"))
    inter = fit_interleaved([(build_model("voxel", VOXEL, data.aabb), _kw("voxel"))], data)
    assert [tuple(r[k] for k in SAME) for r in inter] == [tuple(r[k] for k in SAME)
                                                         for r in alone]
    assert [r["steps"] for r in alone] == [3, 6]


def test_interleaved_jobs_each_train_their_steps(data):
    jobs = [(build_model("voxel", VOXEL, data.aabb), {**_kw("voxel"), "steps": 12}),
            (build_model("ngp", HASH, data.aabb), {**_kw("hash"), "steps": 9})]
    out = fit_interleaved(jobs, data)
    assert [(r["method"], r["steps"]) for r in out] == [
        ("voxel", 3), ("voxel", 6), ("voxel", 9), ("voxel", 12), ("hash", 3), ("hash", 6),
        ("hash", 9)]
    assert all(r["seconds"] > 0 and r["cpu_seconds"] > 0 for r in out)
    for name in ("voxel", "hash"):  # each fit learns: held-out PSNR up by half a dB or more
        psnrs = [r["psnr"] for r in out if r["method"] == name]
        assert psnrs[-1] > psnrs[0] + 0.5, (name, psnrs)
    again = fit_interleaved([(build_model("voxel", VOXEL, data.aabb),
                              {**_kw("voxel"), "steps": 12}),
                             (build_model("ngp", HASH, data.aabb), {**_kw("hash"), "steps": 9})],
                            data)
    assert [r["psnr"] for r in again] == [r["psnr"] for r in out]  # deterministic
