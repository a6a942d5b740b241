"""The avatar trainer: learning, checkpoints and resume, evaluation, renders, reenactment;
frames read on first use, and bad frames found while training."""

from __future__ import annotations

import json

import pytest
import torch

from nerf_edu.avatar.config import AvatarConfig, AvatarError
from nerf_edu.avatar.runs import evaluate_avatar_run, render_avatar_run
from nerf_edu.avatar.train import eval_indices, train_avatar

SMALL = dict(scene_size=32, scene_frames=12, scene_test=2, n_samples=20, batch_rays=256,
             workers=2, field={"encoding": {"otype": "HashGrid", "n_levels": 6,
                                            "n_features_per_level": 2, "log2_hashmap_size": 13,
                                            "base_resolution": 8, "finest_resolution": 128}})


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    out = tmp_path_factory.mktemp("avatar") / "run"
    cfg = AvatarConfig(**SMALL, steps=150, eval_every=10, checkpoint_every=50, eval_frames=1)
    return train_avatar(cfg, out=out, show_progress=False)


def test_short_run_learns(trained):
    psnrs = [r["psnr"] for r in trained.history]
    assert trained.history[0]["step"] == 10 and trained.history[-1]["step"] == 150
    assert psnrs[-1] > psnrs[0] + 3.0, psnrs
    final = trained.final
    assert 0.0 < final["ssim"] <= 1.0 and final["frames"] == 2
    assert 0.5 < final["dropped_fraction"] < 1.0


def test_run_folder_layout(trained):
    run = trained.run_dir
    assert AvatarConfig.from_json(run / "config.json") == trained.config
    records = json.loads((run / "metrics.json").read_text())["records"]
    assert [r["step"] for r in records] == [r["step"] for r in trained.history]
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == [
        "step_0000100.pt", "step_0000150.pt"]
    assert (run / "renders" / "step_0000150.png").is_file()


def test_checkpoint_resume_gives_the_same_state(tmp_path, trained):
    cfg = AvatarConfig(**SMALL, steps=12, eval_every=100, checkpoint_every=6)
    straight = train_avatar(cfg, out=tmp_path / "a", data=trained.data, show_progress=False)
    train_avatar(cfg, out=tmp_path / "b", data=trained.data, show_progress=False, until=6)
    resumed = train_avatar(cfg, out=tmp_path / "b", data=trained.data, show_progress=False,
                           resume=True)
    a, b = straight.field.state_dict(), resumed.field.state_dict()
    assert a.keys() == b.keys()
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0)
    assert resumed.final["psnr"] == straight.final["psnr"]


def test_resume_errors(tmp_path, trained):
    cfg = AvatarConfig(**SMALL, steps=2, eval_every=2)
    with pytest.raises(AvatarError, match="no config.json"):
        train_avatar(cfg, out=tmp_path / "none", resume=True, data=trained.data,
                     show_progress=False)
    train_avatar(cfg, out=tmp_path / "r", data=trained.data, show_progress=False)
    with pytest.raises(AvatarError, match="already holds a run"):
        train_avatar(cfg, out=tmp_path / "r", data=trained.data, show_progress=False)
    other = AvatarConfig(**{**SMALL, "n_samples": 10}, steps=2, eval_every=2)
    with pytest.raises(AvatarError, match="n_samples"):
        train_avatar(other, out=tmp_path / "r", resume=True, data=trained.data,
                     show_progress=False)


def test_config_validation():
    with pytest.raises(ValueError, match="model"):
        AvatarConfig(model="mesh")
    with pytest.raises(ValueError, match="expression"):
        AvatarConfig(expression="lips")
    with pytest.raises(ValueError, match="steps"):
        AvatarConfig(steps=0)
    with pytest.raises(ValueError, match="unknown"):
        AvatarConfig.from_dict({"stepz": 3})


def test_eval_and_render(trained, tmp_path):
    rec = evaluate_avatar_run(trained.run_dir, device="cpu", show_progress=False)
    assert rec["step"] == 150 and rec["frames"] == 2
    assert rec["psnr"] == pytest.approx(trained.final["psnr"], abs=1e-6)
    paths = render_avatar_run(trained.run_dir, out=tmp_path / "r", device="cpu",
                              show_progress=False)
    assert [p.suffix for p in paths] == [".png", ".png", ".gif"]
    from PIL import Image

    with Image.open(paths[0]) as img:
        assert img.size == (3 * 32, 32)  # ground truth | prediction | error


def test_reenact_with_a_new_sequence(trained, tmp_path):
    from nerf_edu.avatar.scene import make_head_scene

    driver = make_head_scene(tmp_path / "driver", size=32, n_frames=4, n_test=1, n_val=1, seed=3,
                             show_progress=False)
    paths = render_avatar_run(trained.run_dir, reenact=driver, out=tmp_path / "re",
                              device="cpu", show_progress=False)
    assert len(paths) == 5 and paths[-1].name == "reenact.gif"


def test_a_step_reads_only_the_frames_it_draws():
    """Nothing is prepared before the first step: a run of one step with 2 frames per step
    and no background reader has read 2 training frames (and built their geometry), not 10."""
    cfg = AvatarConfig(**{**SMALL, "workers": 0}, steps=1, eval_every=1, frames_per_step=2)
    result = train_avatar(cfg, show_progress=False)
    train = result.data.train
    assert len(train) == 10 and train.frames.n_read == 2
    assert train.stats["geometry_builds"] == 2
    assert result.final["frames_read"] == 2 and result.first_step_seconds > 0


def test_eval_indices_spread_over_the_split():
    assert eval_indices(24, 4) == [0, 8, 15, 23]
    assert eval_indices(5, 0) == [0, 1, 2, 3, 4] and eval_indices(3, 7) == [0, 1, 2]


def _scene_with_a_broken_frame(tmp_path, frame: int):
    from nerf_edu.avatar.scene import make_head_scene

    root = make_head_scene(tmp_path / "data", size=16, n_frames=14, n_test=2, n_val=1,
                           subdivisions=3, show_progress=False)
    (root / "images" / f"{frame:05d}.png").write_bytes(b"\x89PNG\r\n\x1a\ngarbage")
    return root


def test_a_broken_frame_found_while_training_leaves_a_new_run_folder_as_it_was(tmp_path):
    """A frame read on first use (here by the background reader, since one step draws only
    2 of the 12 training frames) that turns out broken stops the run with the loader's
    one-line message; the new run had no checkpoint yet, so its folder is as it was."""
    from nerf_edu.data.errors import DatasetError

    root = _scene_with_a_broken_frame(tmp_path, 9)
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine\n")
    cfg = AvatarConfig(data=str(root), steps=1, eval_every=1, frames_per_step=2,
                       batch_rays=16, n_samples=8)
    with pytest.raises(DatasetError, match=r"frames\[9\].file_path"):
        train_avatar(cfg, out=out, show_progress=False)
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]
    with pytest.raises(DatasetError):
        train_avatar(cfg, out=tmp_path / "new", show_progress=False)
    assert not (tmp_path / "new").exists()


def test_undo_new_run_keeps_a_run_that_has_a_checkpoint(tmp_path):
    from nerf_edu.run.checkpoint import save_checkpoint
    from nerf_edu.run.runs import undo_new_run

    class Bad(ValueError):
        pass

    run = tmp_path / "run"
    with pytest.raises(Bad), undo_new_run(run, (Bad,)):
        (run / "checkpoints").mkdir(parents=True)
        (run / "config.json").write_text("{}")
        save_checkpoint(run / "checkpoints", 1, {"x": torch.zeros(1)})
        raise Bad("a broken frame")
    assert (run / "config.json").is_file() and (run / "checkpoints" / "step_0000001.pt").is_file()
    with pytest.raises(KeyError), undo_new_run(tmp_path / "other", (Bad,)):
        (tmp_path / "other").mkdir()
        raise KeyError("not a data error: left alone")
    assert (tmp_path / "other").is_dir()


def test_window_of_frames_when_the_cache_holds_fewer_than_the_sequence(trained):
    """With a cache of ~3 frames' geometry, each step draws from a window of 3 frames that
    moves on by one frame per step through shuffles of all frames: each frame enters once per
    epoch, every frame is covered, and a step builds at most one new frame's geometry."""
    from nerf_edu.avatar.bvh import MeshBVH
    from nerf_edu.avatar.frames import FrameStore

    full = trained.data.train
    n_v, n_f = len(full.frames.canonical), len(full.frames.triangles)
    estimate = MeshBVH.bytes_for(n_v, n_f) + 24 * n_v + 2**16  # what window_size assumes
    assert 0.7 * full.geometry(0).nbytes < estimate < 1.5 * full.geometry(0).nbytes
    store = FrameStore(full.frames, cache_mb=3.5 * estimate / 2**20, n_samples=8)
    assert store.window_size() == 3 and full.window(5) == list(range(len(full)))
    n = len(store)
    windows = [store.window(s, seed=1) for s in range(2 * n)]
    assert all(len(w) == 3 for w in windows)
    entered = [w[0] for w in windows[:n]]  # the frame each step lets go: one epoch
    assert sorted(entered) == list(range(n))  # one epoch: every frame once
    assert windows[0] == store.window(0, seed=1) and windows[0] != store.window(0, seed=2)
    for a, b in zip(windows, windows[1:], strict=False):
        assert a[1:] == b[:-1]  # moves on by one frame
    builds = store.stats["geometry_builds"]
    for s in range(6):
        for j in store.window(s, seed=1):
            store.geometry(j)
    assert store.stats["geometry_builds"] - builds <= 3 + 5


def test_variants_share_the_frames_but_march_as_their_model(trained):
    """The static baseline trained on an avatar run's data marches world points (not the
    avatar's canonical ones), on the same frames, read once, and the same trees."""
    cfg = AvatarConfig(**{**SMALL, "model": "static", "expression": "none"}, steps=2,
                       eval_every=2)
    static = train_avatar(cfg, data=trained.data, show_progress=False)
    store = static.data.train
    assert store is not trained.data.train and not store.deform and trained.data.train.deform
    assert store.frames is trained.data.train.frames and store._cache is trained.data.train._cache
    again = train_avatar(AvatarConfig(**SMALL, steps=2, eval_every=2), data=trained.data,
                         show_progress=False)
    assert again.data.train is trained.data.train  # same config: the very same stores


def test_a_capture_trains_for_a_time_budget_unless_told_otherwise(monkeypatch, tmp_path):
    """`nerf-edu train --data DIR` without --steps or --max-seconds trains for DATA_SECONDS
    (the learning rate decays over that time), not for a step count; either option, or the
    built-in scene, keeps the step count."""
    from nerf_edu.avatar import runs
    from nerf_edu.avatar.config import DATA_SECONDS

    seen = []

    class Stop(Exception):
        pass

    def fake_train(config, **_):
        seen.append(config)
        raise Stop

    monkeypatch.setattr(runs, "train_avatar", fake_train)
    for options in ({"data": str(tmp_path)}, {"data": str(tmp_path), "steps": 50},
                    {"data": str(tmp_path), "max_seconds": 9.0}, {}):
        with pytest.raises(Stop):
            runs.main_job(options, out=tmp_path / "run", log=lambda *_: None)
    budget, steps, seconds, builtin = seen
    assert budget.max_seconds == DATA_SECONDS and budget.steps >= 10**6
    assert steps.steps == 50 and steps.max_seconds is None
    assert seconds.max_seconds == 9.0
    assert builtin.max_seconds is None and builtin.steps == AvatarConfig().steps
