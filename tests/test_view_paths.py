"""`nerf-edu render RUN --path orbit|spiral`: the cameras of the two paths (they look at the
centre / the focus point, the orbit keeps its distance and elevation, any world orientation
works), the intrinsics at a chosen size, and an end-to-end video whose frames are the run's
renders; one-line errors that leave existing files alone."""

from __future__ import annotations

import json
import math

import imageio.v2 as imageio
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from nerf_edu.cli import main
from nerf_edu.data.scenes import camera_positions, look_at
from nerf_edu.render import Intrinsics
from nerf_edu.train import TrainConfig, train
from nerf_edu.view.paths import (
    frame_count,
    mean_up,
    orbit_path,
    path_intrinsics,
    spiral_path,
    write_video,
)
from nerf_edu.view.scene import RunScene
from tests.conftest import SMALL_HASH

#: The built-in scenes' training cameras (radius 4 about the origin, z up).
TRAIN = np.stack([look_at(p) for p in camera_positions("train", 48)])


def looks_at(c2w: np.ndarray, target) -> np.ndarray:
    """cos of the angle between each camera's viewing axis (−z) and the direction to target."""
    to = np.asarray(target) - c2w[:, :3, 3]
    to /= np.linalg.norm(to, axis=1, keepdims=True)
    return np.einsum("ij,ij->i", -c2w[:, :3, 2], to)


def is_rigid(c2w: np.ndarray) -> bool:
    r = c2w[:, :3, :3]
    return bool(np.allclose(r @ r.transpose(0, 2, 1), np.eye(3), atol=1e-9)
                and np.allclose(np.linalg.det(r), 1) and np.allclose(c2w[:, 3], [0, 0, 0, 1]))


def test_orbit_circles_the_centre_at_the_training_distance_and_elevation():
    n = 16
    path = orbit_path(TRAIN, n, center=(0.0, 0.0, 0.0))
    assert path.shape == (n, 4, 4) and is_rigid(path)
    pos = path[:, :3, 3]
    assert np.allclose(looks_at(path, (0, 0, 0)), 1)
    assert np.allclose(np.linalg.norm(pos, axis=1), 4.0)  # the training cameras' radius
    # the mean up of the golden-spiral cameras is +z within a degree; the orbit is a circle
    # perpendicular to it at the cameras' mean elevation above the plane it defines
    up = mean_up(TRAIN)
    assert np.degrees(np.arccos(up[2])) < 1.0
    elevation = np.degrees(np.arcsin(pos @ up / 4.0))
    train_elevation = np.degrees(np.arcsin(TRAIN[:, :3, 3] @ up / 4.0)).mean()
    assert np.allclose(elevation, train_elevation) and 20 < train_elevation < 25
    assert (path[:, :3, 1] @ up > 0.9).all()  # up is up in every frame
    # evenly spaced, starting at the first training camera's azimuth, the loop closed
    e1 = TRAIN[0, :3, 3] - (TRAIN[0, :3, 3] @ up) * up
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    azimuth = np.unwrap(np.arctan2(pos @ e2, pos @ e1))
    assert np.allclose(np.diff(azimuth), 2 * math.pi / n) and abs(azimuth[0]) < 1e-9


def test_paths_follow_any_orientation_of_the_world():
    """A capture whose up is not +z (the fox's is whatever its file says): rotating and
    shifting the training cameras rotates and shifts the path with them."""
    rot = Rotation.from_euler("zyx", [40, -65, 120], degrees=True).as_matrix()
    move = np.eye(4)
    move[:3, :3], move[:3, 3] = rot, [0.3, -2.0, 5.0]
    moved = move @ TRAIN
    centre = move[:3, 3]
    for make in (orbit_path, spiral_path):
        expected = move @ make(TRAIN, 12, center=(0.0, 0.0, 0.0))
        assert np.allclose(make(moved, 12, center=centre), expected, atol=1e-9), make.__name__
    assert np.allclose(mean_up(moved), rot @ mean_up(TRAIN))


def test_fox_orbit_looks_at_the_fox(shared_data):
    frames = json.loads((shared_data / "fox" / "transforms.json").read_text())["frames"]
    c2w = np.array([f["transform_matrix"] for f in frames], dtype=np.float64)
    centre = np.zeros(3)  # the centre of the fox's scene box (offset 0.5, scale 0.33)
    path = orbit_path(c2w, 10, center=centre)
    assert np.allclose(looks_at(path, centre), 1) and is_rigid(path)
    dist = np.linalg.norm(c2w[:, :3, 3] - centre, axis=1).mean()
    assert np.allclose(np.linalg.norm(path[:, :3, 3] - centre, axis=1), dist)
    assert (path[:, :3, 1] @ mean_up(c2w) > 0.5).all()


def test_spiral_circles_the_mean_camera_and_looks_at_the_focus():
    n = 40
    path = spiral_path(TRAIN, n, center=(0.0, 0.0, 0.0))
    assert path.shape == (n, 4, 4) and is_rigid(path)
    # every camera looks at one point: on the mean viewing axis at the centre's depth
    mean_pos = TRAIN[:, :3, 3].mean(axis=0)
    forward = -TRAIN[:, :3, 2].sum(axis=0)
    forward /= np.linalg.norm(forward)
    focus = mean_pos + ((np.zeros(3) - mean_pos) @ forward) * forward
    assert np.allclose(looks_at(path, focus), 1)
    # about the mean camera, within the 90th percentile of the training offsets, a loop
    offsets = path[:, :3, 3] - mean_pos
    assert np.linalg.norm(offsets.mean(axis=0)) < 0.2 * np.linalg.norm(offsets, axis=1).mean()
    steps = np.linalg.norm(np.diff(path[:, :3, 3], axis=0, append=path[:1, :3, 3]), axis=1)
    assert steps.max() < 2 * np.median(steps)  # no jump where the loop closes
    assert (path[:, :3, 1] @ mean_up(TRAIN) > 0).all()


def test_frame_count_and_intrinsics():
    assert frame_count(1, 4) == 4 and frame_count(2, 29.97) == 60
    with pytest.raises(ValueError, match="no frame"):
        frame_count(0.01, 10)
    with pytest.raises(ValueError, match="positive"):
        frame_count(-1, 10)
    k = Intrinsics(50.0, 50.0, 32.0, 24.0, 64, 48)
    assert path_intrinsics(k) == Intrinsics(50.0, 50.0, 32.0, 24.0, 64, 48)
    assert path_intrinsics(k, size=(128, 96)) == Intrinsics(100.0, 100.0, 64.0, 48.0, 128, 96)
    wide = path_intrinsics(k, size=(64, 32))  # another aspect: same width and field of view
    assert (wide.fx, wide.fy, wide.cx, wide.cy) == (50.0, 50.0, 32.0, 16.0)
    small = path_intrinsics(k, downscale=3)  # rounded down to even sizes
    assert (small.w, small.h) == (20, 16) and small.fx == pytest.approx(50 * 20 / 64)


# --------------------------------------------------------------------------------------------
# End to end
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def ngp_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("paths") / "run"
    cfg = TrainConfig(scene="shapes", scene_size=24, model="ngp", field=SMALL_HASH, steps=30,
                      eval_every=30, batch_rays=256, lr=1e-2, lr_final=1e-2, step_size=0.08,
                      grid_resolution=16, grid_every=8, eval_views=1, device="cpu")
    train(cfg, out=run, show_progress=False)
    return run


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    return float(10 * np.log10(1.0 / np.mean((a - b) ** 2)))


def test_render_orbit_writes_the_run_renders_as_a_video(ngp_run, capsys):
    assert main(["render", str(ngp_run), "--path", "orbit", "--seconds", "1", "--fps", "4",
                 "--device", "cpu"]) == 0
    out = ngp_run / "renders" / "orbit.mp4"
    assert f"wrote {out}: 4 frames of 24x24 px at 4 fps" in capsys.readouterr().out
    frames = np.stack(imageio.mimread(out, format="FFMPEG")).astype(np.float64) / 255
    assert frames.shape == (4, 24, 24, 3)
    assert imageio.get_reader(out, format="FFMPEG").get_meta_data()["fps"] == 4
    scene = RunScene.open(ngp_run, device="cpu")
    c2w, ks = scene.cameras("train")
    first = orbit_path(c2w, 4, center=scene.aabb.mean(axis=0))[0]
    expected = scene.render(first, path_intrinsics(ks[0]))
    assert expected.std() > 0.05  # a picture, not a blank frame
    assert psnr(frames[0], expected) >= 30  # H.264 at CRF 10 in 4:2:0 colour: lossy, slightly
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")]


def test_render_spiral_at_a_chosen_size(ngp_run, tmp_path, capsys):
    out = tmp_path / "v" / "spiral.mp4"
    assert main(["render", str(ngp_run), "--path", "spiral", "--seconds", "0.5", "--fps", "6",
                 "--size", "32x20", "--out", str(out), "--device", "cpu"]) == 0
    frames = imageio.mimread(out, format="FFMPEG")
    assert len(frames) == 3 and frames[0].shape == (20, 32, 3)


def test_held_out_renders_are_unchanged_without_path(ngp_run, tmp_path, capsys):
    assert main(["render", str(ngp_run), "--out", str(tmp_path / "pngs"), "--device",
                 "cpu"]) == 0
    assert sorted(p.suffix for p in (tmp_path / "pngs").iterdir())[-1] == ".png"


@pytest.mark.parametrize("args, message", [
    (["--seconds", "2"], "--seconds: only for camera-path videos"),
    (["--path", "orbit", "--size", "31x20"], "even widths and heights"),
    (["--path", "orbit", "--size", "big"], "is not a size WxH"),
    (["--path", "orbit", "--size", "32x20", "--downscale", "2"], "pass one of them"),
    (["--path", "orbit", "--downscale", "0.5"], "--downscale: must be a number >= 1"),
    (["--path", "orbit", "--seconds", "0.01", "--fps", "10"], "is no frame"),
    (["--path", "orbit", "--fps", "0"], "--fps: must be a positive number"),
    (["--path", "orbit", "--out", "{tmp}/v.gif"], "is not an .mp4 file"),
    (["--path", "orbit", "--out", "{tmp}/keep.mp4"], "exists and a video is never overwritten"),
    (["--path", "circle"], "invalid choice"),
])
def test_bad_path_options_are_one_line_errors(ngp_run, tmp_path, capsys, args, message):
    (tmp_path / "keep.mp4").write_text("keep me")
    args = [a.format(tmp=tmp_path) for a in args]
    assert main(["render", str(ngp_run), *args, "--device", "cpu"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and message in err, err
    assert (tmp_path / "keep.mp4").read_text() == "keep me"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.mp4"]


def test_an_avatar_video_plays_the_test_frames_along_the_path(tmp_path, capsys):
    """An avatar run: video frame i is test frame i mod frames, seen from path camera i."""
    from nerf_edu.avatar.config import AvatarConfig
    from nerf_edu.avatar.train import train_avatar
    from nerf_edu.view.scene import AvatarRunScene, open_scene

    run = tmp_path / "avatar"
    train_avatar(AvatarConfig(scene_size=24, scene_frames=8, scene_test=2, steps=4,
                              eval_every=4, batch_rays=64, n_samples=12, device="cpu"),
                 out=run, show_progress=False)
    assert main(["render", str(run), "--path", "spiral", "--seconds", "1", "--fps", "3",
                 "--device", "cpu"]) == 0
    frames = np.stack(imageio.mimread(run / "renders" / "spiral.mp4", format="FFMPEG"))
    scene = open_scene(run, device="cpu")
    assert isinstance(scene, AvatarRunScene) and scene.frames == 2
    c2w, ks = scene.cameras("train")
    path = spiral_path(c2w, 3, center=scene.aabb.mean(axis=0))
    k = path_intrinsics(ks[0])
    assert frames.shape == (3, k.h, k.w, 3)
    for i in (0, 1, 2):
        expected = scene.render(path[i], k, frame=i % 2)
        assert psnr(frames[i] / 255.0, expected) >= 30, i


def test_an_interrupted_video_leaves_nothing_behind(tmp_path):
    out = tmp_path / "v.mp4"

    def frames():
        for i in range(5):
            if i == 2:
                raise KeyboardInterrupt
            yield np.full((8, 8, 3), i / 4)

    with pytest.raises(KeyboardInterrupt):
        write_video(out, frames(), 4, show_progress=False)
    assert not list(tmp_path.iterdir())
    write_video(out, (np.full((8, 8, 3), i / 4) for i in range(3)), 4, show_progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["v.mp4"]
    assert len(imageio.mimread(out, format="FFMPEG")) == 3
