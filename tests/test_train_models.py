"""`--model ngp` and `--model voxel` in the trainer: PSNR rises on the built-in scene through the
packed renderer, the occupancy grid is checkpointed so resume is bit-identical, the skipped
share of samples is recorded, and bad options are one-line CLI errors."""

from __future__ import annotations

import json

import pytest
import torch

from nerf_edu.cli import main
from nerf_edu.data import load_transforms, write_scene
from nerf_edu.train import MODELS, TrainConfig, evaluate_run, latest_checkpoint, load_checkpoint
from nerf_edu.train import train as train_run
from nerf_edu.train.models import REGISTRY, skipped_fraction
from nerf_edu.train.rendering import ray_bounds
from tests.conftest import SMALL_HASH

SMALL_VOXEL = {"encoding": {"otype": "VoxelGrid", "resolution": 24, "n_features": 4},
               "density_mlp": {"width": 32, "depth": 1}, "color_mlp": {"width": 32, "depth": 1}}
# constant lr 1e-2 (instant-ngp's), coarse marching step and grid: a few seconds per run
TINY = dict(batch_rays=256, lr=1e-2, lr_final=1e-2, step_size=0.08, grid_resolution=16,
            grid_every=8, eval_views=1, chunk_rays=4096, device="cpu")


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = write_scene("sphere", tmp_path_factory.mktemp("scene") / "sphere", size=20,
                       n_train=12, n_val=2, n_test=2)
    return load_transforms(root)


def test_registry_names_the_models():
    assert tuple(REGISTRY) == MODELS == ("nerf", "ngp", "voxel")
    cfg = TrainConfig(model="ngp", field={"encoding": {"log2_hashmap_size": 12}})
    assert cfg.field["encoding"]["log2_hashmap_size"] == 12
    assert cfg.field["encoding"]["n_levels"] == 8  # the rest from the CPU default
    assert TrainConfig.from_json(cfg.to_json()) == cfg  # config.json rebuilds the field
    assert skipped_fraction(30, 120) == 0.75


@pytest.mark.parametrize("model, field, steps", [("ngp", SMALL_HASH, 60),
                                                 ("voxel", SMALL_VOXEL, 60)])
def test_psnr_rises_well_above_first_evaluation(scene, model, field, steps):
    cfg = TrainConfig(model=model, field=field, steps=steps, eval_every=steps // 4, **TINY)
    result = train_run(cfg, dataset=scene, show_progress=False)
    psnrs = [r["psnr"] for r in result.history]
    assert psnrs[-1] > psnrs[0] + 6.0, psnrs  # measured: about +11.5 dB
    for r in result.history:
        assert r["seconds"] > 0 and r["samples"] > 0 and 0 <= r["skipped_fraction"] < 1
        assert 0 < r["fraction_occupied"] <= 1
        assert r["method"].startswith(model)
    assert set(result.fields) == {"field", "grid"}


def test_skipped_fraction_counts_what_the_grid_leaves_out(scene):
    """--no-occupancy skips nothing; a grid with the x < 0 half marked empty skips exactly the
    fixed steps whose midpoints fall there (brute-force count per ray)."""
    cfg = TrainConfig(model="ngp", field=SMALL_HASH, steps=1, eval_every=1, **TINY)
    off = train_run(TrainConfig.from_dict({**cfg.to_dict(), "occupancy": False}),
                    dataset=scene, show_progress=False)
    assert off.final["skipped_fraction"] == 0.0 and off.final["fraction_occupied"] == 1.0
    spec = REGISTRY["ngp"]
    fields = spec.build(cfg, scene.aabb, scene.aabb_scale)
    grid = fields["grid"]
    cells = grid.cell_coords(torch.arange(grid.n_cells)).float()
    centers = grid.lo[0] + (cells + 0.5) / grid.resolution * (grid.hi[0] - grid.lo[0])
    grid.occupied[0] = centers[:, 0] > 0
    o, d = scene.train.rays(0)
    out = spec.render_image(cfg, fields, o, d, scene.aabb, background=scene.background)
    # brute force: every fixed step of every ray, kept where its midpoint's cell is occupied
    near, far = ray_bounds(o.reshape(-1, 3), d.reshape(-1, 3), scene.aabb, cfg.near_min)
    kept = dense = 0
    for n, f, oo, dd in zip(near, far, o.reshape(-1, 3), d.reshape(-1, 3), strict=True):
        k = int(torch.ceil((f - n).clamp(min=0) / cfg.step_size))
        t = n + (torch.arange(k) + 0.5) * cfg.step_size
        t = torch.minimum(t, (n + torch.arange(k) * cfg.step_size + f) / 2)  # last segment
        mid = oo + dd * t[:, None]
        kept += int(grid.is_occupied(mid).sum())
        dense += k
    assert out["samples_dense"] == dense and out["samples_evaluated"] == kept
    assert 0.2 < skipped_fraction(kept, dense) < 0.8


def test_resume_is_bit_identical_with_the_occupancy_grid(scene, tmp_path):
    cfg = TrainConfig(model="ngp", field=SMALL_HASH, steps=12, eval_every=6,
                      checkpoint_every=6, keep_checkpoints=5, **TINY)
    straight = train_run(cfg, out=tmp_path / "a", dataset=scene, show_progress=False)
    train_run(cfg, out=tmp_path / "b", dataset=scene, show_progress=False, until=6)
    resumed = train_run(cfg, out=tmp_path / "b", resume=True, dataset=scene,
                        show_progress=False)
    for name in ("field", "grid"):
        a, b = straight.fields[name].state_dict(), resumed.fields[name].state_dict()
        assert set(a) == set(b) and all(torch.equal(a[k], b[k]) for k in a), name
    assert int(resumed.fields["grid"].n_updates) == 2  # steps 1 and 9
    sa = load_checkpoint(latest_checkpoint(tmp_path / "a" / "checkpoints"))
    assert {"values", "occupied", "n_updates"} <= set(sa["modules"]["grid"])
    assert [r["psnr"] for r in straight.history] == [r["psnr"] for r in resumed.history]
    assert [r["skipped_fraction"] for r in straight.history] == [
        r["skipped_fraction"] for r in resumed.history]
    saved = json.loads((tmp_path / "b" / "config.json").read_text())
    assert saved["model"] == "ngp" and saved["field"]["encoding"]["log2_hashmap_size"] == 12
    rec = evaluate_run(tmp_path / "b", dataset=scene, device="cpu")
    assert rec["step"] == 12 and rec["views"] == 2 and 0 <= rec["skipped_fraction"] < 1


@pytest.mark.parametrize(
    "extra, needle",
    [
        (["--grid-resolution", "0"], "--grid-resolution: must be a positive integer"),
        (["--grid-every", "-2"], "--grid-every: must be a positive integer"),
        (["--epsilon", "1.5"], "--epsilon: must be in [0, 1)"),
        (["--step-size", "-1"], "--step-size: must be a positive number"),
        (["--field", "{bad"], "--field: not valid JSON"),
        (["--field", "[1]"], "--field: must be a JSON object"),
        (["--field", '{"encoding": 3}'], "field: the ngp field needs an 'encoding' object"),
        (["--field", '{"colour_mlp": {}}', "--scene-size", "8"], "unknown field(s)"),
    ],
)
def test_cli_ngp_errors_are_one_line(capsys, tmp_path, extra, needle):
    out = tmp_path / "run"
    code = main(["train", "--model", "ngp", "--steps", "1", "--out", str(out), *extra])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert needle in err, err
    assert not (out / "config.json").exists()  # no run folder left behind


def test_cli_trains_ngp_without_occupancy(capsys, tmp_path, monkeypatch):
    monkeypatch.setenv("NERF_EDU_CACHE", str(tmp_path / "cache"))
    run = tmp_path / "run"
    field = json.dumps(SMALL_HASH)
    assert main(["train", "--model", "ngp", "--scene", "sphere", "--scene-size", "12",
                 "--field", field, "--no-occupancy", "--epsilon", "1e-4", "--step-size", "0.1",
                 "--steps", "2", "--eval-every", "2", "--batch-rays", "64", "--eval-views", "1",
                 "--device", "cpu", "--out", str(run)]) == 0
    assert "val PSNR" in capsys.readouterr().out
    cfg = TrainConfig.from_json(run / "config.json")
    assert not cfg.occupancy and cfg.epsilon == 1e-4 and cfg.model == "ngp"
    rec = json.loads((run / "metrics.json").read_text())["records"][-1]
    assert rec["fraction_occupied"] == 1.0 and 0 <= rec["skipped_fraction"] < 1


def test_random_background_recomposites_the_targets(scene):
    from nerf_edu.train.trainer import _random_background_alphas, _targets

    assert scene.train.alphas is not None  # the built-in scenes are RGBA
    assert _random_background_alphas(TrainConfig(), scene, "cpu") is None  # nerf: off
    alphas = _random_background_alphas(TrainConfig(model="ngp"), scene, "cpu")
    colors = scene.train.images.reshape(-1, 3)
    idx = torch.arange(colors.shape[0])
    target, bg = _targets(colors, idx, scene.background, alphas,
                          torch.Generator().manual_seed(0))
    opaque, empty = alphas == 1, alphas == 0
    assert opaque.any() and empty.any()
    assert torch.equal(target[opaque], colors[opaque])  # objects keep their colour
    torch.testing.assert_close(target[empty], bg[empty])  # empty pixels show the new background
