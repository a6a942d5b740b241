"""The trainer shaped for real captures: a samples budget per step, a time budget, strided
periodic evaluations, and the automatic settings for captures with aabb_scale > 1."""

from __future__ import annotations

import math

import pytest
import torch

from nerf_edu.data import load_transforms, write_scene
from nerf_edu.run.schedule import learning_rate
from nerf_edu.train import TrainConfig, latest_checkpoint, load_checkpoint, train
from nerf_edu.train.trainer import BUDGET_RAYS, next_batch_rays, pixel_stride
from tests.conftest import SMALL_HASH

TINY = dict(model="ngp", field=SMALL_HASH, batch_rays=64, lr=1e-2, lr_final=1e-2,
            step_size=0.08, grid_resolution=16, grid_every=4, eval_views=1, chunk_rays=4096,
            device="cpu")


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = write_scene("sphere", tmp_path_factory.mktemp("scene") / "sphere", size=20,
                       n_train=8, n_val=2, n_test=2)
    return load_transforms(root)


def test_next_batch_rays_spends_the_budget_within_bounds():
    assert next_batch_rays(65536, samples=64 * 580, rays=64) == 112  # the fox before pruning
    assert next_batch_rays(65536, samples=2048 * 32, rays=2048) == 2048
    assert next_batch_rays(65536, samples=10, rays=1000) == BUDGET_RAYS[1]  # nearly all empty
    assert next_batch_rays(65536, samples=0, rays=1000) == BUDGET_RAYS[1]
    assert next_batch_rays(100, samples=10**6, rays=10) == BUDGET_RAYS[0]


@pytest.mark.parametrize("h,w,most,stride", [(20, 20, None, 1), (20, 20, 400, 1),
                                             (20, 20, 399, 2), (240, 135, 16384, 2),
                                             (1920, 1080, 16384, 12), (5, 7, 1, 7)])
def test_pixel_stride_is_the_smallest_that_fits(h, w, most, stride):
    assert pixel_stride(h, w, most) == stride
    if most is not None:
        assert math.ceil(h / stride) * math.ceil(w / stride) <= most
        if stride > 1:
            assert math.ceil(h / (stride - 1)) * math.ceil(w / (stride - 1)) > most


def test_learning_rate_follows_the_larger_of_steps_and_seconds_done():
    cfg = TrainConfig(steps=10**9, max_seconds=100.0, lr=1e-2, lr_final=1e-3)
    assert learning_rate(cfg, 5, 0.0) == pytest.approx(1e-2)
    assert learning_rate(cfg, 5, 50.0) == pytest.approx(1e-2 * 0.1 ** 0.5)
    assert learning_rate(cfg, 5, 500.0) == pytest.approx(1e-3)
    assert learning_rate(TrainConfig(steps=10, lr=1e-2, lr_final=1e-3), 5, 1e9) == \
        pytest.approx(1e-2 * 0.1 ** 0.5)  # no time budget: steps only


def test_automatic_settings_only_for_grid_models_on_large_boxes():
    ngp, nerf = TrainConfig(model="ngp"), TrainConfig()
    assert ngp.samples_budget(4.0) == 2**16 and ngp.samples_budget(1.0) == 0
    assert ngp.samples_cap(4.0) == 128 and ngp.samples_cap(1.0) is None
    assert nerf.samples_budget(4.0) == 0
    explicit = TrainConfig(model="ngp", batch_samples=0, max_samples_per_ray=0)
    assert explicit.samples_budget(4.0) == 0 and explicit.samples_cap(4.0) is None
    assert TrainConfig(model="ngp", batch_samples=5000).samples_budget(1.0) == 5000


@pytest.mark.parametrize("field,value,match", [
    ("batch_samples", -1, "batch_samples: must be an integer >= 0"),
    ("batch_samples", 2.5, "batch_samples: must be an integer >= 0"),
    ("max_seconds", 0, "max_seconds: must be a positive number"),
    ("max_seconds", float("inf"), "max_seconds: must be a positive number"),
    ("max_samples_per_ray", -3, "max_samples_per_ray: must be an integer >= 0"),
    ("eval_pixels", 0, "eval_pixels: must be a positive integer"),
])
def test_bad_values_name_the_option(field, value, match):
    with pytest.raises(ValueError, match=match):
        TrainConfig(**{field: value})


def test_samples_budget_sizes_the_batch_and_resumes_bit_for_bit(scene, tmp_path):
    cfg = TrainConfig(steps=12, eval_every=4, checkpoint_every=4, keep_checkpoints=5,
                      batch_samples=3000, **TINY)
    straight = train(cfg, out=tmp_path / "a", dataset=scene, show_progress=False)
    rays = [r["batch_rays"] for r in straight.history]
    spent = [r["samples"] for r in straight.history]
    assert rays[0] != cfg.batch_rays and len(set(rays)) > 1, rays  # the batch follows the budget
    assert all(1500 < s < 6000 for s in spent), spent
    train(cfg, out=tmp_path / "b", dataset=scene, show_progress=False, until=8)
    resumed = train(cfg, out=tmp_path / "b", resume=True, dataset=scene, show_progress=False)
    a, b = straight.fields["field"].state_dict(), resumed.fields["field"].state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert [r["batch_rays"] for r in resumed.history] == rays
    assert load_checkpoint(latest_checkpoint(tmp_path / "b" / "checkpoints"))["batch_rays"] == \
        rays[-1]


def test_an_evaluation_that_spends_the_budget_still_ends_at_full_size(scene, tmp_path,
                                                                      monkeypatch):
    """A periodic (strided) evaluation that uses up max_seconds ends the run at that step, with
    the full-size evaluation and a checkpoint — not with the strided record as the last."""
    from nerf_edu.train import trainer

    real = trainer.evaluate

    def slow_periodic(*args, **kwargs):  # periodic evaluations report 100 s
        out = real(*args, **kwargs)
        return {**out, "seconds": 100.0} if kwargs.get("max_pixels") is not None else out

    monkeypatch.setattr(trainer, "evaluate", slow_periodic)
    cfg = TrainConfig(steps=10**9, max_seconds=50.0, eval_every=3, eval_pixels=100, **TINY)
    result = train(cfg, out=tmp_path / "t", dataset=scene, show_progress=False)
    assert [(r["step"], r["eval_stride"]) for r in result.history] == [(3, 2), (3, 1)]
    assert load_checkpoint(latest_checkpoint(tmp_path / "t" / "checkpoints"))["step"] == 3


def test_time_budget_stops_evaluates_at_full_size_and_saves(scene, tmp_path):
    cfg = TrainConfig(steps=10**9, max_seconds=2.0, eval_every=3, eval_pixels=100, **TINY)
    result = train(cfg, out=tmp_path / "t", dataset=scene, show_progress=False)
    *periodic, final = result.history
    assert final["elapsed_seconds"] >= 2.0 and final["step"] < 10**9
    assert periodic and all(r["eval_stride"] == 2 for r in periodic)  # 20 × 20 > 100 pixels
    assert final["eval_stride"] == 1
    state = load_checkpoint(latest_checkpoint(tmp_path / "t" / "checkpoints"))
    assert state["step"] == final["step"] and state["elapsed_seconds"] >= 2.0
    # resuming a spent budget trains no further step
    again = train(cfg, out=tmp_path / "t", resume=True, dataset=scene, show_progress=False)
    assert again.history[-1]["step"] == final["step"]
