"""The benchmark fits (nerf_edu.bench.grids) are the trainer's own steps: one config trained
through fit_interleaved equals train(config), several interleaved each train their steps."""

from __future__ import annotations

import pytest

from nerf_edu.bench.grids import fit_config, fit_field, fit_interleaved
from nerf_edu.train import TrainConfig, load_dataset, train

VOXEL = {"encoding": {"otype": "VoxelGrid", "resolution": 8, "n_features": 4}}
HASH = {"encoding": {"otype": "HashGrid", "n_levels": 4, "n_features_per_level": 2,
                     "log2_hashmap_size": 10, "base_resolution": 4, "per_level_scale": 1.5}}
SAME = ("step", "psnr", "ssim", "loss", "samples_per_ray", "fraction_occupied")


@pytest.fixture(scope="module")
def data():
    return load_dataset(TrainConfig(scene="sphere", scene_size=12))


def _config(model, field, steps=6, eval_every=3):
    return fit_config(model, field, steps=steps, fast=True, scene="sphere", scene_size=12,
                      batch_rays=64, batch_samples=0, eval_every=eval_every)


def test_a_fit_is_the_trainer(data):
    cfg = _config("voxel", VOXEL)
    alone = fit_field(cfg, data)
    trained = train(cfg, dataset=data, show_progress=False).history
    assert [tuple(r[k] for k in SAME) for r in alone] == [tuple(r[k] for k in SAME)
                                                         for r in trained]
    assert [r["steps"] for r in alone] == [3, 6]
    # the settings are the CLI's: only what fit_config sets differs from TrainConfig()
    assert set(alone[-1]["options"]) == {"model", "field", "steps", "scene", "scene_size",
                                         "batch_rays", "batch_samples", "eval_every",
                                         "eval_views", "checkpoint_every"}
    assert cfg.grid_every == TrainConfig().grid_every and cfg.step_size is None
    assert cfg.lr_final < cfg.lr  # the learning rate decays, as in `nerf-edu train`


def test_interleaved_runs_each_train_their_steps(data):
    configs = {"voxel": _config("voxel", VOXEL, 40, 10), "hash": _config("ngp", HASH, 30, 10)}
    out, runs = fit_interleaved(configs, data)
    assert [(r["method"], r["steps"]) for r in out] == [
        ("voxel", 10), ("voxel", 20), ("voxel", 30), ("voxel", 40), ("hash", 10), ("hash", 20),
        ("hash", 30)]
    assert sorted(runs) == ["hash", "voxel"] and all(run.finished for run in runs.values())
    assert all(r["seconds"] > 0 and r["cpu_seconds"] > 0 and r["params"] > 0 for r in out)
    for name in ("voxel", "hash"):  # each fit learns: held-out PSNR up by half a dB or more
        psnrs = [r["psnr"] for r in out if r["method"] == name]
        assert psnrs[-1] > psnrs[0] + 0.5, (name, psnrs)
    again, _ = fit_interleaved({"voxel": _config("voxel", VOXEL, 40, 10),
                                "hash": _config("ngp", HASH, 30, 10)}, data)
    assert [r["psnr"] for r in again] == [r["psnr"] for r in out]  # deterministic
    alone = fit_field(_config("ngp", HASH, 30, 10), data)  # interleaving changes nothing
    assert [r["psnr"] for r in alone] == [r["psnr"] for r in out if r["method"] == "hash"]
