"""The live viewer without a browser: the camera conversion, the progressive levels, the render
loop of one browser (a stand-in client), the training hook, the lock, the CLI.

The browser itself is exercised by tests/test_view_browser.py.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from nerf_edu.render import Intrinsics, pixel_rays
from nerf_edu.view.scene import RunScene, TurnLock, look_at_c2w
from nerf_edu.view.viewer import (
    RayClock,
    Viewer,
    c2w_from_viser,
    fov_of,
    intrinsics_from_fov,
    is_being_trained,
    level_sizes,
    resized,
    rows_of,
    to_uint8,
    viser_from_c2w,
)

ROOT = Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------------------------------
# Cameras
# --------------------------------------------------------------------------------------------


def _random_rotations(n, seed=0):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def test_viser_camera_to_opengl_c2w():
    """viser's wxyz is R_world_camera with OpenCV axes (x right, y down, z forward): the GL
    camera's x is R's x, its y is -R's y and it looks down -z = R's z."""
    from viser import transforms as tf

    for q in _random_rotations(20):
        r = tf.SO3(q).as_matrix()
        c2w = c2w_from_viser([1.0, 2.0, 3.0], q)
        np.testing.assert_allclose(c2w[:3, 0], r[:, 0], atol=1e-12)
        np.testing.assert_allclose(c2w[:3, 1], -r[:, 1], atol=1e-12)
        np.testing.assert_allclose(-c2w[:3, 2], r[:, 2], atol=1e-12)  # where it looks
        np.testing.assert_allclose(c2w[:3, 3], [1.0, 2.0, 3.0])
        position, wxyz = viser_from_c2w(c2w)
        np.testing.assert_allclose(tf.SO3(wxyz).as_matrix(), r, atol=1e-12)
        np.testing.assert_allclose(position, [1.0, 2.0, 3.0])


def test_a_look_at_camera_round_trips():
    c2w = look_at_c2w([3.0, -1.0, 2.0], [0.0, 0.0, 0.5])
    position, wxyz = viser_from_c2w(c2w)
    np.testing.assert_allclose(c2w_from_viser(position, wxyz), c2w, atol=1e-12)


def test_intrinsics_of_a_canvas():
    k = intrinsics_from_fov(np.pi / 2, 640, 480)
    assert (k.fx, k.fy, k.cx, k.cy, k.w, k.h) == pytest.approx((240, 240, 320, 240, 640, 480))
    assert fov_of(k) == pytest.approx(np.pi / 2)


def test_a_band_of_rows_has_the_rays_of_the_whole_image():
    k = intrinsics_from_fov(0.7, 37, 23)
    c2w = torch.as_tensor(look_at_c2w([2.0, 1.0, 1.0], [0.0, 0.0, 0.0]))
    o, d = pixel_rays(k, c2w)
    ob, db = pixel_rays(rows_of(k, 5, 12), c2w)
    torch.testing.assert_close(db, d[5:12], rtol=0, atol=1e-12)
    torch.testing.assert_close(ob, o[5:12])


def test_a_coarse_level_covers_the_same_view():
    """A level's pixels tile the canvas's image plane: the corner rays are the canvas's."""
    k = intrinsics_from_fov(0.9, 64, 48)
    small = resized(k, 13, 10)
    corners = torch.tensor([[0.0, 0.0], [1.0, 1.0]])
    _, d = pixel_rays(k, torch.eye(4, dtype=torch.float64), corners * torch.tensor([64, 48]),
                      center=0.0)
    _, ds = pixel_rays(small, torch.eye(4, dtype=torch.float64),
                       corners * torch.tensor([13, 10]), center=0.0)
    torch.testing.assert_close(d, ds)


def test_levels_grow_to_the_canvas():
    for w, h, rays in [(640, 480, 3000), (1920, 1080, 500), (300, 200, 1e9), (50, 40, 1)]:
        sizes = level_sizes(w, h, rays)
        assert sizes[-1] == (w, h)
        assert min(sizes[0]) >= min(8, w, h)
        areas = [a * b for a, b in sizes]
        assert areas == sorted(areas) and len(set(areas)) == len(areas)
        assert all(areas[-1] >= 2 * a for a in areas[:-1])
    assert level_sizes(300, 200, 1e9) == [(300, 200)]  # fast enough: the canvas at once


def test_ray_clock_follows_the_renders():
    clock = RayClock.fit((16, 0.002), (1600, 0.042))
    assert clock.overhead == pytest.approx(0.002)
    assert clock.seconds_per_ray == pytest.approx(0.040 / 1600)
    for _ in range(20):  # the renders get four times slower (a busier CPU)
        clock.update(0.002 + 1e-4 * 1000, 1000)
    assert clock.seconds_per_ray == pytest.approx(1e-4, rel=1e-3)
    assert clock.rays(0.102) == pytest.approx(1000, abs=2)


# --------------------------------------------------------------------------------------------
# The lock and the training hook
# --------------------------------------------------------------------------------------------


def test_turn_lock_lets_a_waiting_thread_in_between_steps():
    """A loop that takes the lock again right after releasing it (a training) cannot starve a
    thread waiting for it (the viewer): each of the viewer's turns comes within a step."""
    lock, stop, steps = TurnLock(), threading.Event(), [0]

    def train():
        while not stop.is_set():
            with lock:
                time.sleep(0.002)
                steps[0] += 1

    trainer = threading.Thread(target=train)
    trainer.start()
    try:
        waits = []
        for _ in range(20):
            before = steps[0]
            with lock:
                waits.append(steps[0] - before)
            time.sleep(0.001)
        assert max(waits) <= 2, waits
    finally:
        stop.set()
        trainer.join()
    assert not lock.locked()


def _tiny_training(**kw):
    from nerf_edu.train import TrainConfig
    from nerf_edu.train.trainer import Training

    config = TrainConfig(scene="sphere", model="nerf", scene_size=8, steps=6, batch_rays=32,
                         n_coarse=4, n_fine=0, width=8, depth=1, eval_every=3, eval_views=1)
    return Training(config, **kw)


def test_the_step_hook_changes_nothing():
    plain = _tiny_training()
    losses = [s.loss for s in plain.steps()]
    hooked = _tiny_training()
    lock, seen = TurnLock(), []
    hooked.step_lock, hooked.on_step = lock, lambda step: seen.append((step.step,
                                                                       lock.locked()))
    assert [s.loss for s in hooked.steps()] == losses
    assert seen == [(i, False) for i in range(1, 7)]  # after each step, the lock released
    for name, field in plain.fields.items():
        if field is not None:
            for a, b in zip(field.state_dict().values(),
                            hooked.fields[name].state_dict().values(), strict=True):
                assert torch.equal(a, b)


# --------------------------------------------------------------------------------------------
# One browser's render loop, with a stand-in client
# --------------------------------------------------------------------------------------------


class Handle(SimpleNamespace):
    def on_update(self, callback):
        self.callback = callback
        return callback


class FakeGui:
    def add_folder(self, *a, **k):
        return contextlib.nullcontext()

    def add_text(self, label, value, **k):
        return Handle(label=label, value=value)

    def add_slider(self, label, **k):
        return Handle(label=label, value=k.get("initial_value", 0))


class FakeScene:
    def __init__(self):
        self.images, self.nodes = [], []

    def set_background_image(self, image, format="auto", jpeg_quality=None):
        self.images.append((time.perf_counter(), format, np.array(image)))

    def add_camera_frustum(self, name, **k):
        self.nodes.append(name)
        return Handle(name=name, visible=k.get("visible", True), image=k.get("image"))

    def add_line_segments(self, name, **k):
        self.nodes.append(name)
        return Handle(name=name, visible=k.get("visible", True))


class FakeCamera:
    """What viser's CameraHandle reports of a browser."""

    def __init__(self, c2w, fov=0.8, width=96, height=64):
        self._callbacks = []
        self.image_width, self.image_height, self.fov = width, height, fov
        self.move(c2w)

    def move(self, c2w):
        self.position, self.wxyz = viser_from_c2w(c2w)
        self.update_timestamp = time.time()
        for cb in self._callbacks:
            cb(self)

    def on_update(self, callback):
        self._callbacks.append(callback)


class FakeClient:
    def __init__(self, camera, client_id=0):
        self.client_id, self.camera = client_id, camera
        self.gui, self.scene = FakeGui(), FakeScene()


class ColourScene:
    """A scene whose image is the ray directions as colours, rendered in ``seconds_per_ray``."""

    kind = "nerf"

    def __init__(self, seconds_per_ray=0.0):
        self.config = SimpleNamespace(model="test")
        self.run_dir, self.step, self.lock = None, 0, threading.Lock()
        self.seconds_per_ray, self.renders = seconds_per_ray, []
        self.aabb = np.array([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])

    def cameras(self, split="train"):
        c2w = np.stack([look_at_c2w([3 * np.cos(a), 3 * np.sin(a), 1.0], [0.0, 0.0, 0.0])
                        for a in np.linspace(0, 2 * np.pi, 6, endpoint=False)])
        return c2w, [Intrinsics(20.0, 20.0, 8.0, 8.0, 16, 16)] * len(c2w)

    def default_camera(self, split="test", index=0):
        c2w, ks = self.cameras()
        return c2w[index], ks[index]

    def render(self, c2w, k, *, frame=None):
        _, d = pixel_rays(k, torch.as_tensor(np.asarray(c2w)))
        time.sleep(self.seconds_per_ray * k.w * k.h)
        self.renders.append((time.perf_counter(), k.w, k.h))
        return (0.5 + 0.5 * d).numpy().astype(np.float32)


def _wait(condition, timeout=20.0):
    deadline = time.perf_counter() + timeout
    while not condition():
        assert time.perf_counter() < deadline, "timed out"
        time.sleep(0.01)


@pytest.fixture
def viewer_of():
    made = []

    def make(scene, **kw):
        v = Viewer(scene, port=0, log=lambda *a: None, **kw)
        made.append(v)
        return v

    yield make
    for v in made:
        v.close()


def test_coarse_first_then_finer_up_to_a_png_of_the_canvas(viewer_of):
    scene = ColourScene(seconds_per_ray=2e-5)
    v = viewer_of(scene)
    c2w = look_at_c2w([2.0, 2.0, 1.0], [0.0, 0.0, 0.0])
    client = FakeClient(FakeCamera(c2w, width=160, height=120))
    v._connect(client)
    _wait(lambda: client.scene.images and client.scene.images[-1][1] == "png")
    assert v.frames_sent[0].kind == "preview"  # every page's first background
    frames = [f for f in v.frames_sent if f.kind != "partial" and f.client == 0]
    assert frames[0].kind == "move" and frames[0].format == "jpeg"
    assert (frames[-1].width, frames[-1].height, frames[-1].format) == (160, 120, "png")
    areas = [f.width * f.height for f in frames]
    assert areas == sorted(areas) and len(frames) >= 2
    # the final image is the scene's render of the browser's camera, pixel for pixel
    k = intrinsics_from_fov(client.camera.fov, 160, 120)
    expected = to_uint8(scene.render(c2w_from_viser(client.camera.position,
                                                    client.camera.wxyz), k))
    np.testing.assert_array_equal(client.scene.images[-1][2], expected)
    # the training cameras and the box follow the first image
    _wait(lambda: "/scene_box" in client.scene.nodes)
    assert sum(n.startswith("/cameras/") for n in client.scene.nodes) == 6
    # at rest, nothing more is rendered
    n = len(scene.renders)
    time.sleep(0.5)
    assert len(scene.renders) == n


def test_a_moved_camera_drops_the_refinement_in_progress(viewer_of):
    scene = ColourScene(seconds_per_ray=4e-5)  # a canvas of 240x180 takes 1.7 s
    v = viewer_of(scene, rest_seconds=0.0)
    camera = FakeCamera(look_at_c2w([2.0, 2.0, 1.0], [0.0, 0.0, 0.0]), width=240,
                        height=180)
    client = FakeClient(camera)
    v._connect(client)
    _wait(lambda: any(f.kind == "partial" and f.level == f.levels - 1 for f in v.frames_sent))
    moved = time.perf_counter()
    camera.move(look_at_c2w([-2.0, 2.0, 1.0], [0.0, 0.0, 0.0]))
    _wait(lambda: any(f.kind == "move" and f.time > moved for f in v.frames_sent))
    after = [f for f in v.frames_sent if f.time > moved]
    assert after[0].kind in ("move", "partial")  # at most one band of the old view
    assert next(f for f in after if f.kind == "move").time - moved < 0.6
    assert not [f for f in after[:after.index(next(f for f in after if f.kind == "move"))]
                if f.kind == "refine"]


def test_a_live_scene_is_drawn_again_within_its_share_of_the_time(viewer_of):
    """A training's steps change the fields: the resting view is drawn again (at a level that
    fits ``refresh_seconds``, then finer), the renders taking at most ``refresh_share`` of the
    time (plus one burst)."""
    scene = ColourScene(seconds_per_ray=2e-5)
    v = viewer_of(scene, live=True, refresh_share=0.2, refresh_burst=0.3, min_refresh=0.1,
                  refresh_seconds=0.1)
    client = FakeClient(FakeCamera(look_at_c2w([2.0, 2.0, 1.0], [0.0, 0.0, 0.0]), width=200,
                                   height=150))
    v._connect(client)
    _wait(lambda: client.scene.images and client.scene.images[-1][1] == "png")
    start, n = time.perf_counter(), len(scene.renders)
    while time.perf_counter() - start < 3.0:  # a training's steps
        scene.step += 1
        v.changed()
        time.sleep(0.01)
    window = time.perf_counter() - start
    spent = sum(scene.seconds_per_ray * w * h for _, w, h in scene.renders[n:])
    refreshes = [f for f in v.frames_sent if f.kind == "refresh"]
    assert refreshes, "a changed scene was never drawn again"
    assert refreshes[-1].step > 0 and refreshes[0].level < refreshes[0].levels - 1
    assert 0.05 * window < spent <= 0.2 * window + 0.3 + 0.1, (spent, window)
    time.sleep(0.5)  # the training stopped: the view is refined to the canvas again
    _wait(lambda: client.scene.images[-1][1] == "png")


def test_a_moving_camera_leaves_a_training_half_the_time(viewer_of):
    scene = ColourScene(seconds_per_ray=2e-5)
    v = viewer_of(scene, live=True, moving_share=0.5)
    camera = FakeCamera(look_at_c2w([2.0, 2.0, 1.0], [0.0, 0.0, 0.0]), width=200, height=150)
    v._connect(FakeClient(camera))
    time.sleep(0.3)
    start, n = time.perf_counter(), len(scene.renders)
    angle = 0.0
    while time.perf_counter() - start < 2.0:  # the mouse orbits
        angle += 0.05
        camera.move(look_at_c2w([2 * np.cos(angle), 2 * np.sin(angle), 1.0], [0.0, 0.0, 0.0]))
        time.sleep(0.01)
    window = time.perf_counter() - start
    spent = sum(scene.seconds_per_ray * w * h for _, w, h in scene.renders[n:])
    moves = [f for f in v.frames_sent if f.kind == "move" and f.time > start]
    assert len(moves) >= 0.25 * window / v.moving_seconds
    assert spent <= 0.5 * window + 2 * v.moving_seconds, (spent, window)


def test_the_final_view_is_the_run_scenes_render(tmp_path, viewer_of):
    """Bands of rows at full size give the image RunScene renders in one piece."""
    from nerf_edu.train import TrainConfig, train

    run = tmp_path / "run"
    train(TrainConfig(scene="sphere", model="nerf", scene_size=8, steps=2, batch_rays=64,
                      n_coarse=4, n_fine=0, width=8, depth=1), out=run, show_progress=False)
    scene = RunScene.open(run, device="cpu")
    v = viewer_of(scene, moving_seconds=0.003)
    c2w, _ = scene.default_camera()
    client = FakeClient(FakeCamera(c2w, width=320, height=240))
    v._connect(client)
    _wait(lambda: client.scene.images and client.scene.images[-1][1] == "png")
    assert any(f.kind == "partial" or f.kind == "refine" for f in v.frames_sent)
    view = v.clients()[0].read_view()
    np.testing.assert_array_equal(client.scene.images[-1][2],
                                  to_uint8(scene.render(view.c2w, view.k)))


# --------------------------------------------------------------------------------------------
# A run trained elsewhere, the CLI
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    from nerf_edu.train import TrainConfig, train

    run = tmp_path_factory.mktemp("viewer") / "run"
    train(TrainConfig(scene="sphere", model="nerf", scene_size=8, steps=2, batch_rays=64,
                      n_coarse=4, n_fine=0, width=8, depth=1), out=run, show_progress=False)
    return run


def test_a_run_training_elsewhere_is_recognised(tiny_run):
    assert not is_being_trained(tiny_run)
    holder = subprocess.Popen(
        [sys.executable, "-c", "import fcntl, sys, time; f = open(sys.argv[1], 'a+'); "
         "fcntl.flock(f, fcntl.LOCK_EX); print('locked', flush=True); time.sleep(60)",
         str(tiny_run / ".lock")], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        assert is_being_trained(tiny_run)
    finally:
        holder.kill()
        holder.wait()
    assert not is_being_trained(tiny_run)


def _nerf_edu(*args):
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen([sys.executable, "-m", "nerf_edu.cli", *args], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _read_until(proc, text, timeout=120.0):
    lines, deadline = [], time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line)
        if text in line:
            return line, lines
    proc.kill()
    raise AssertionError(f"never printed {text!r}:\n{''.join(lines)}")


def _url(line):
    return next(w for w in line.split() if w.startswith("http://"))


def test_cli_view_serves_the_run(tiny_run):
    proc = _nerf_edu("view", str(tiny_run), "--port", "0")
    try:
        line, _ = _read_until(proc, "http://")
        assert "step 2" in line
        with urllib.request.urlopen(_url(line), timeout=30) as response:
            assert response.status == 200
            assert b"<html" in response.read(2000).lower()
    finally:
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=30) == 0


def test_cli_view_of_a_folder_without_a_run_is_one_line(tmp_path):
    proc = _nerf_edu("view", str(tmp_path / "nothing"))
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 2
    assert out.strip().count("\n") == 0 and "not a run folder" in out


def test_cli_train_with_the_viewer(tmp_path):
    run = tmp_path / "run"
    proc = _nerf_edu("train", "--scene", "sphere", "--model", "nerf", "--scene-size", "8",
                     "--steps", "30", "--batch-rays", "32", "--n-coarse", "4", "--n-fine", "0",
                     "--width", "8", "--depth", "1", "--out", str(run), "--view",
                     "--view-port", "0")
    try:
        line, _ = _read_until(proc, "nerf-edu view: the training at")
        with urllib.request.urlopen(_url(line), timeout=30) as response:
            assert response.status == 200
        _, lines = _read_until(proc, "training done")
        assert any("val PSNR" in x for x in lines)
    finally:
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=30) == 0
    assert (run / "checkpoints").is_dir() and list((run / "checkpoints").glob("*.pt"))


# --------------------------------------------------------------------------------------------
# Avatar runs: a test frame from any camera
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def avatar_run(tmp_path_factory):
    from nerf_edu.avatar.config import AvatarConfig
    from nerf_edu.avatar.train import train_avatar

    run = tmp_path_factory.mktemp("avatar") / "run"
    config = AvatarConfig(scene_size=24, scene_frames=8, scene_test=2, steps=4, eval_every=4,
                          batch_rays=64, n_samples=12)
    train_avatar(config, out=run, show_progress=False)
    return run


def test_avatar_scene_renders_a_frame_from_any_camera(avatar_run):
    from nerf_edu.avatar.train import render_frame
    from nerf_edu.view.scene import AvatarRunScene, open_scene

    scene = open_scene(avatar_run, device="cpu")
    assert isinstance(scene, AvatarRunScene) and scene.frames == 2
    store = scene.data.test
    for j in range(scene.frames):  # the frame's own camera: the evaluation's render
        c2w, k = store.frames.c2w[j], store.intrinsics
        own, _ = render_frame(scene.fields["field"], store, j)
        np.testing.assert_array_equal(scene.render(c2w, k, frame=j), own.numpy())
    c2w, k = scene.default_camera()
    turned = look_at_c2w(c2w[:3, 3] + np.array([0.3, 0.1, 0.0]), scene.aabb.mean(0),
                         up=(0.0, 1.0, 0.0))
    wide = intrinsics_from_fov(fov_of(k), 40, 30)
    image = scene.render(turned, wide, frame=1)
    assert image.shape == (30, 40, 3) and np.isfinite(image).all()
    assert not np.array_equal(image, scene.render(c2w, wide, frame=1))
    with pytest.raises(ValueError, match="test frame"):
        scene.render(c2w, k, frame=2)


def test_avatar_viewer_has_a_frame_slider(avatar_run, viewer_of):
    from nerf_edu.view.scene import open_scene

    scene = open_scene(avatar_run, device="cpu")
    v = viewer_of(scene)
    c2w, _ = scene.default_camera()
    client = FakeClient(FakeCamera(c2w, fov=0.5, width=48, height=36))
    v._connect(client)
    _wait(lambda: client.scene.images and client.scene.images[-1][1] == "png")
    cv = v.clients()[0]
    first = client.scene.images[-1][2]
    n = len(client.scene.images)
    cv.gui_frame.value = 1
    cv.gui_frame.callback(None)
    _wait(lambda: len(client.scene.images) > n and client.scene.images[-1][1] == "png")
    assert cv.read_view().frame == 1
    assert not np.array_equal(client.scene.images[-1][2], first)


def test_view_run_loads_each_new_checkpoint(tmp_path):
    from nerf_edu.train import TrainConfig, train
    from nerf_edu.view.viewer import view_run

    run = tmp_path / "run"
    config = TrainConfig(scene="sphere", model="nerf", scene_size=8, steps=4, batch_rays=32,
                         n_coarse=4, n_fine=0, width=8, depth=1, checkpoint_every=2)
    train(config, out=run, show_progress=False, until=2)
    lines = []
    v = view_run(run, port=0, device="cpu", log=lines.append, block=False)
    try:
        assert v.scene.step == 2 and "step 2" in lines[0]
        version = v.version
        train(config, out=run, resume=True, show_progress=False)
        time.sleep(1.5)
        assert v.scene.step == 2  # no browser: nothing is loaded
        v._connect(FakeClient(FakeCamera(v.scene.default_camera()[0], width=32, height=24)))
        _wait(lambda: v.scene.step == 4)
        assert v.version > version and any("showing step 4" in x for x in lines)
    finally:
        v.close()


def test_avatar_training_with_the_viewer(tmp_path):
    """`nerf-edu train --view` for the avatar: the viewer sees the live field, step by step."""
    from nerf_edu.avatar.config import AvatarConfig
    from nerf_edu.avatar.train import train_avatar
    from nerf_edu.view.viewer import view_training

    viewers = []
    config = AvatarConfig(scene_size=24, scene_frames=8, scene_test=2, steps=3, eval_every=3,
                          batch_rays=64, n_samples=12)
    result = train_avatar(config, show_progress=False, on_start=lambda run: viewers.append(
        view_training(run, port=0, log=lambda *a: None)))
    v = viewers[0]
    try:
        assert v.scene.step == 3 and v.version == 3 and v.frames == 2
        assert v.scene.fields["field"] is result.field
    finally:
        v.close()


def test_step_turns_run_renders_in_the_training_thread_between_steps():
    """train --view: a render asked from a viewer thread runs in the training's thread after
    its step, never during one; after the training, in the asking thread; errors come back."""
    from nerf_edu.view.scene import StepTurns

    turns = StepTurns()
    trainer, in_step, seen = threading.get_ident(), threading.Event(), []

    def render():
        assert not in_step.is_set(), "a render ran during a step"
        seen.append(threading.get_ident())
        return len(seen)

    results, errors = [], []

    def viewer():
        results.extend(turns.run(render) for _ in range(3))
        try:
            turns.run(lambda: 1 / 0)
        except ZeroDivisionError as err:
            errors.append(err)

    thread = threading.Thread(target=viewer)
    with turns.step_lock:  # the training's first step makes it the serving thread
        thread.start()
        time.sleep(0.05)
    for _ in range(200):
        with turns.step_lock:
            in_step.set()
            time.sleep(0.002)
            in_step.clear()
        if not thread.is_alive():
            break
    thread.join(timeout=5)
    assert results == [1, 2, 3] and seen == [trainer] * 3 and len(errors) == 1
    turns.retire()
    other = []
    t = threading.Thread(target=lambda: other.append(turns.run(threading.get_ident)))
    t.start()
    t.join(timeout=5)
    assert other == [t.ident]


class _TorchCalls(torch.overrides.TorchFunctionMode):
    """The torch functions called in the thread that entered it (the mode is per thread)."""

    def __init__(self):
        super().__init__()
        self.calls = []

    def __torch_function__(self, func, types, args=(), kwargs=None):
        self.calls.append(getattr(func, "__name__", repr(func)))
        return func(*args, **(kwargs or {}))


def _render_from_a_viewer_thread(scene, c2w, k, **kw):
    """``scene.render`` asked from a viewer thread while this (the training's) thread serves
    between its steps: the image, and the torch functions the viewer thread called."""
    from nerf_edu.view.scene import StepTurns

    scene.lock = turns = StepTurns()
    out, calls = [], []

    def viewer():
        with _TorchCalls() as mode:
            torch.zeros(1)  # the mode sees this thread's calls: the check below can fail
            out.append(scene.render(c2w, k, **kw))
        assert mode.calls[:1] == ["zeros"], mode.calls[:3]
        # grad mode is a flag of the thread (render's no_grad), not an operator
        calls.extend(c for c in mode.calls[1:] if c != "_set_grad_enabled")

    thread = threading.Thread(target=viewer)
    with turns.step_lock:
        thread.start()
        time.sleep(0.05)
    while thread.is_alive():
        with turns.step_lock:
            time.sleep(0.002)
    thread.join()
    turns.retire()
    assert out, "the viewer thread's render failed"
    return out[0], calls


def test_a_render_for_the_viewer_calls_no_torch_in_the_viewer_thread(tiny_run, avatar_run):
    """Every torch operation of a render, down to the rays and the clamp, runs in the
    training's thread: a viewer thread that ran even one parallel operator would get an
    OpenMP team of its own, and with more OpenMP threads than cores libgomp stops spinning
    at its barriers — measured on 2 cores: 6 000 sleeps and wake-ups a second in the
    training's threads and two thirds of its steps per second with nothing rendered."""
    from nerf_edu.view.scene import open_scene

    for run, kw in ((tiny_run, {}), (avatar_run, {"frame": 1})):
        scene = open_scene(run, device="cpu")
        c2w, k = scene.default_camera()
        direct = scene.render(c2w, k, **kw)
        image, calls = _render_from_a_viewer_thread(scene, c2w, k, **kw)
        assert calls == [], f"{run.name}: torch called in the viewer thread: {calls[:5]}"
        assert isinstance(image, np.ndarray) and image.dtype == np.float32
        np.testing.assert_array_equal(image, direct)
