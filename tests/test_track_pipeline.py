"""`nerf-edu track` end to end: a video the package renders with known meshes and camera is
tracked, and the tracked meshes and poses are compared with the truth; bad inputs are one-line
errors that leave what is on disk as it was. Needs mediapipe (the tracker's extra) and the
ICT face model and video in ../shared/data."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mediapipe", reason="the tracker's extra (pip install mediapipe==0.10.14)")

#: Tolerances of the end-to-end test on the 30-frame ICT video below, with the true focal
#: length given. Measured (mediapipe 0.10.14, refinement on): face RMS 9.4 mm median, 14.6 mm
#: at worst; rotation 3.0 deg median, 5.6 deg at worst; frame-to-frame inconsistency 6.3 mm;
#: landmark reprojection 1.42 px median. Most of the RMS is depth and identity, which one
#: camera sees least; the tolerances leave about a third of headroom.
MESH_RMS_MM = 12.0
POSE_DEG = 7.5
INCONSISTENT_MM = 8.5
MEDIAN_PX = 2.0


@pytest.fixture(scope="module")
def ict_full(shared_data) -> Path:
    return shared_data / "ict_face" / "ict_face_full.npz"


@pytest.fixture(scope="module")
def scene(ict_full, tmp_path_factory):
    """The ICT head on a 30-frame random sequence at 256² (the package's own renderer), and
    its frames composited over a plain grey wall as a folder of PNGs: a video whose every
    mesh, expression and camera is known."""
    from nerf_edu.avatar.ict import make_ict_scene
    from nerf_edu.track.truth import render_video

    base = tmp_path_factory.mktemp("ict-video")
    root = make_ict_scene(base / "scene", ict_full, size=256, n_frames=30, n_test=5, n_val=2,
                          show_progress=False)
    camera = json.loads((root / "transforms_train.json").read_text())
    return root, render_video(root, base / "frames"), camera


@pytest.fixture(scope="module")
def tracked(scene, ict_full, tmp_path_factory):
    from nerf_edu.track.pipeline import track_video

    root, frames, camera = scene
    out = tmp_path_factory.mktemp("tracked") / "head"
    result = track_video(frames, out, size=256, ict=ict_full, focal=camera["fl_x"],
                         test_frames=5, show_progress=False, log=lambda *_: None)
    return result, out


def test_a_rendered_video_is_tracked_to_its_true_meshes_and_poses(scene, tracked, ict_full):
    """The tracked mesh of every frame, in the camera's frame (a crop moves no camera), lies
    within MESH_RMS_MM of the true one over the face (RMS over the face region's vertices;
    median, and 1.6 times that at worst), the head's rotation within POSE_DEG (half of it in
    the median), the error that varies from frame to frame (what
    blurs an avatar) within INCONSISTENT_MM, the landmarks reproject within MEDIAN_PX."""
    from nerf_edu.avatar.ict import read_ict_model
    from nerf_edu.track.truth import compare_with_truth

    root, _, _ = scene
    result, out = tracked
    errors = compare_with_truth(out, root, read_ict_model(ict_full))
    info = json.loads((out / "track.json").read_text())
    print(f"face RMS {np.median(errors['rms_mm']):.2f} mm median, {errors['rms_mm'].max():.2f} "
          f"max; rotation {np.median(errors['rotation_deg']):.2f} deg median, "
          f"{errors['rotation_deg'].max():.2f} max; inconsistency "
          f"{errors['inconsistency_mm']:.2f} mm; landmarks "
          f"{info['reprojection_px']['median']:.2f} px")
    assert len(errors["rms_mm"]) == 30
    assert np.median(errors["rms_mm"]) < MESH_RMS_MM
    assert errors["rms_mm"].max() < 1.6 * MESH_RMS_MM
    assert np.median(errors["rotation_deg"]) < POSE_DEG / 2
    assert errors["rotation_deg"].max() < POSE_DEG
    assert errors["inconsistency_mm"] < INCONSISTENT_MM
    assert info["reprojection_px"]["median"] < MEDIAN_PX
    assert result.median_error_px == pytest.approx(info["reprojection_px"]["median"])


def test_the_tracked_folder_is_what_the_trainer_reads(tracked):
    from nerf_edu.avatar.config import AvatarConfig
    from nerf_edu.avatar.insta import load_insta
    from nerf_edu.avatar.train import train_avatar

    result, out = tracked
    train = load_insta(out, "train")
    test = load_insta(out, "test")
    assert len(train) == 25 and len(test) == 5 and train.depth is not None
    assert train.expressions.shape[1] == 16 and np.all((train.expressions >= 0)
                                                       & (train.expressions <= 1))
    header = (out / "flame" / "exp" / "00000.txt").read_text().splitlines()[0]
    assert header.startswith("# ICT expression weights") and "reads the first 16" in header
    assert (out / "track.png").is_file() and (out / "canonical.obj").is_file()
    cfg = AvatarConfig(data=str(out), steps=3, eval_every=3, batch_rays=64, n_samples=12,
                       eval_frames=1)
    run = train_avatar(cfg, show_progress=False)
    assert np.isfinite(run.final["psnr"])


def test_out_folder_that_holds_files_is_refused_and_left_alone(scene, tmp_path, ict_full):
    from nerf_edu.cli import main

    out = tmp_path / "taken"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    code = main(["track", str(scene[1]), "--out", str(out), "--ict", str(ict_full)])
    assert code == 2 and (out / "keep.txt").read_text() == "mine"
    assert sorted(p.name for p in out.iterdir()) == ["keep.txt"]


def face_frames(shared_data, n: int, step: int = 10) -> list[np.ndarray]:
    """``n`` frames of the real talking-head video, ``step`` apart."""
    from nerf_edu.track.video import open_frames

    src = open_frames(shared_data / "video" / "wojtek.mp4")
    return [rgb for i, rgb in src if i % step == 0][:n]


def test_frames_without_a_face_are_skipped_then_fail(shared_data, tmp_path, capsys):
    from PIL import Image

    from nerf_edu.track.landmarks import track_landmarks
    from nerf_edu.track.video import TrackError, open_frames

    frames = face_frames(shared_data, 12)
    for k, f in enumerate(frames):
        blank = k in (3, 7)  # two frames of an empty wall
        Image.fromarray(np.full_like(f, 200) if blank else f).save(tmp_path / f"{k:02d}.png")
    src = open_frames(tmp_path)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        track = track_landmarks(src, name=src.frame_name, max_missing=2)
    assert track.missing == [3, 7] and len(track) == 10
    assert any("03.png: no face found; frame skipped" in str(w.message) for w in caught)
    with pytest.raises(TrackError, match=r"07\.png: no face found.*raise --max-missing"):
        track_landmarks(src, name=src.frame_name, max_missing=1)


def test_several_faces_say_which_one_is_kept(shared_data, tmp_path):
    from nerf_edu.track.landmarks import track_landmarks

    frames = face_frames(shared_data, 3)
    import cv2

    pairs = []
    for f in frames:  # the same person twice: large on the left, small on the right
        small = cv2.resize(f, (256, 256), interpolation=cv2.INTER_AREA)
        canvas = np.full((512, 800, 3), 230, np.uint8)
        canvas[:, :512] = f
        canvas[128:384, 530:786] = small
        pairs.append(canvas)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        track = track_landmarks(enumerate(pairs), name=lambda i: f"frame {i}")
    notes = [str(w.message) for w in caught if "faces" in str(w.message)]
    assert notes and "keeping the largest" in notes[0]
    assert track.points[:, :, 0].max() < 512  # the large face, on the left, is the one kept


def test_a_small_head_in_a_large_busy_frame_is_found(shared_data):
    """A head about 150 px tall in a 1920×1080 frame of a busy picture: the crop around the
    face (and the tiled detector for the first frame) find it in every frame."""
    import cv2
    from skimage import data

    from nerf_edu.track.landmarks import track_landmarks
    from nerf_edu.track.matte import PersonSegmenter

    wall = cv2.resize(data.coffee(), (1920, 1080))
    seg = PersonSegmenter()
    scenes = []
    for f in face_frames(shared_data, 8, step=25):
        person = cv2.resize(f, (300, 300), interpolation=cv2.INTER_AREA)
        m = seg(person)[..., None]
        canvas = wall.copy()
        y, x = 600, 1300
        canvas[y:y + 300, x:x + 300] = (m * person + (1 - m) * canvas[y:y + 300, x:x + 300]
                                        ).astype(np.uint8)
        scenes.append(canvas)
    seg.close()
    track = track_landmarks(enumerate(scenes), name=lambda i: f"frame {i}", max_missing=0)
    assert len(track) == 8
    assert track.points[..., 0].min() > 1300 and track.points[..., 1].min() > 600
