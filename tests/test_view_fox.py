"""The camera-path video and the mesh export on a real capture: a short ngp training on the
fox (``../shared/data/fox``, skipped without it), then ``nerf-edu render --path orbit`` and
``nerf-edu export --mesh`` through the command line, as a reader runs them on their own capture.
The built-in scenes' tests (test_view_paths.py, test_view_mesh.py) check the numbers against a
known surface; here the checks are what a real capture allows: the video's frames are the run's
renders of cameras round the fox's centre, and the mesh is a coloured surface inside the scene
box, around the point the training cameras look at."""

from __future__ import annotations

import json
import warnings

import imageio.v2 as imageio
import numpy as np
import pytest
import torch
import trimesh

from nerf_edu.cli import main
from nerf_edu.data import DatasetWarning
from nerf_edu.run.metrics import psnr
from nerf_edu.train import TrainConfig, train
from nerf_edu.view.paths import orbit_path, path_intrinsics
from nerf_edu.view.scene import RunScene
from tests.conftest import SMALL_HASH


@pytest.fixture(scope="module")
def fox_run(shared_data, tmp_path_factory):
    """ngp on the fox at 1/16 size (67 x 120 px): 300 steps of 1024 rays, about 45 s on 2
    cores with the loading — enough for the density to cross the mesh threshold (at 200 steps
    its largest value was barely above it)."""
    run = tmp_path_factory.mktemp("fox") / "run"
    cfg = TrainConfig(data=str(shared_data / "fox"), model="ngp", field=SMALL_HASH,
                      downscale=16, steps=300, eval_every=300, batch_rays=1024, lr=1e-2,
                      eval_views=1, device="cpu")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DatasetWarning)  # 17 of the 67 photos are missing
        train(cfg, out=run, show_progress=False)
    return run


def test_fox_orbit_video_is_the_runs_renders(fox_run, tmp_path, capsys):
    out = tmp_path / "fox-orbit.mp4"
    assert main(["render", str(fox_run), "--path", "orbit", "--seconds", "1", "--fps", "3",
                 "--size", "34x60", "--out", str(out), "--device", "cpu"]) == 0
    assert f"wrote {out}: 3 frames of 34x60 px at 3 fps" in capsys.readouterr().out
    frames = np.stack(imageio.mimread(out, format="FFMPEG")).astype(np.float64) / 255
    assert frames.shape == (3, 60, 34, 3)
    scene = RunScene.open(fox_run, device="cpu")
    c2w, ks = scene.cameras("train")
    path = orbit_path(c2w, 3, center=scene.aabb.mean(axis=0))
    centres = path[:, :3, 3]
    # the orbit keeps the training cameras' mean distance from the centre
    distance = np.linalg.norm(c2w[:, :3, 3] - scene.aabb.mean(axis=0), axis=1).mean()
    assert np.allclose(np.linalg.norm(centres - scene.aabb.mean(axis=0), axis=1), distance,
                       rtol=0.05)
    for i in (0, 2):
        expected = scene.render(path[i], path_intrinsics(ks[0], size=(34, 60)))
        assert expected.std() > 0.03  # the fox, not a blank frame
        # H.264, 4:2:0 colour: lossy
        assert psnr(torch.as_tensor(frames[i]), torch.as_tensor(expected)) >= 28


def test_fox_mesh_is_a_coloured_surface_in_the_scene_box(fox_run, tmp_path, capsys):
    out, rec_file = tmp_path / "fox.ply", tmp_path / "fox.json"
    assert main(["export", str(fox_run), "--mesh", str(out), "--resolution", "64",
                 "--device", "cpu", "--json", str(rec_file)]) == 0
    text = capsys.readouterr().out
    assert "vertices" in text and "Chamfer" not in text  # no true surface for a real capture
    rec = json.loads(rec_file.read_text())
    assert "chamfer" not in rec
    mesh = trimesh.load(out, process=False)
    assert len(mesh.vertices) == rec["vertices"] > 500 and len(mesh.faces) == rec["faces"]
    lo, hi = np.asarray(rec["box"], dtype=np.float64)
    spacing = rec["spacing"]
    assert (mesh.vertices >= lo - spacing).all() and (mesh.vertices <= hi + spacing).all()
    colors = mesh.visual.vertex_colors[:, :3] / 255.0
    assert colors.shape == (len(mesh.vertices), 3) and colors.std() > 0.03
    scene = RunScene.open(fox_run, device="cpu")
    # most of the surface lies within the middle of the box the cameras look into
    centre, extent = scene.aabb.mean(axis=0), np.ptp(scene.aabb, axis=0).max()
    near = np.linalg.norm(mesh.vertices - centre, axis=1) < 0.5 * extent
    assert near.mean() > 0.5, near.mean()
