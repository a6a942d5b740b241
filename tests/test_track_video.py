"""Reading a capture (nerf_edu.track.video), the steady crop and the matte's torso cut: frames
of a video file and of a folder, and one-line errors for what cannot be used."""

from __future__ import annotations

import numpy as np
import pytest

from nerf_edu.track.crop import Crop, steady_crop
from nerf_edu.track.matte import head_matte
from nerf_edu.track.video import TrackError, open_frames

cv2 = pytest.importorskip("cv2", reason="the tracker's extra (opencv, through mediapipe)")


def write_video(path, frames, fps=25):
    h, w = frames[0].shape[:2]
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    for f in frames:
        out.write(np.ascontiguousarray(f[..., ::-1]))
    out.release()
    return path


def gradient_frames(n, h=48, w=64):
    """Frames whose mean brightness is their index (so that order is checkable)."""
    return [np.full((h, w, 3), 10 + 6 * i, np.uint8) for i in range(n)]


def test_a_video_file_is_read_in_order(tmp_path):
    path = write_video(tmp_path / "v.mp4", gradient_frames(14))
    src = open_frames(path)
    assert (src.width, src.height, len(src)) == (64, 48, 14) and src.fps == pytest.approx(25)
    means = [float(rgb.mean()) for _, rgb in src]
    assert len(means) == 14 and np.all(np.diff(means) > 0)


def test_a_folder_of_frames_is_read_in_numeric_order(tmp_path):
    from PIL import Image

    for i, f in enumerate(gradient_frames(12)):  # 0..11, written unpadded: 10 sorts after 9
        Image.fromarray(f).save(tmp_path / f"frame_{i}.png")
    src = open_frames(tmp_path)
    assert [float(rgb.mean()) for _, rgb in src] == [10 + 6 * i for i in range(12)]
    assert src.frame_name(3).endswith("frame_3.png")


def test_unreadable_missing_and_short_inputs_are_one_line_errors(tmp_path):
    bad = tmp_path / "broken.mp4"
    bad.write_bytes(b"\x00not a video" * 100)
    with pytest.raises(TrackError, match="cannot decode.*re-encode"):
        open_frames(bad)
    with pytest.raises(TrackError, match="not found"):
        open_frames(tmp_path / "nothing.mp4")
    short = write_video(tmp_path / "short.mp4", gradient_frames(4))
    with pytest.raises(TrackError, match="4 frames.*at least 10"):
        open_frames(short)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(TrackError, match="0 image files"):
        open_frames(empty)


def test_a_folder_with_a_broken_or_odd_sized_frame_names_it(tmp_path):
    from PIL import Image

    frames = gradient_frames(11)
    for i, f in enumerate(frames):
        Image.fromarray(f).save(tmp_path / f"{i:03d}.png")
    (tmp_path / "005.png").write_bytes(b"garbage")
    with pytest.raises(TrackError, match=r"005\.png: not a readable image"):
        list(open_frames(tmp_path))
    Image.fromarray(np.zeros((10, 10, 3), np.uint8)).save(tmp_path / "005.png")
    with pytest.raises(TrackError, match=r"005\.png: 10x10 px, the first frame is 64x48"):
        list(open_frames(tmp_path))


def test_steady_crop_holds_every_head_and_keeps_the_camera():
    rng = np.random.default_rng(0)
    faces = rng.uniform([300, 200], [500, 300], size=(20, 1, 2)) + rng.uniform(0, 100, (20, 50, 2))
    crop = steady_crop(faces, 1920, 1080, 256)
    out = crop.to_output(faces)
    assert out.min() > 0 and out.max() < 256  # every landmark of every frame inside
    # the principal point of the frame maps with the same affine map as the points
    c = crop.principal_point(1920, 1080)
    np.testing.assert_allclose(c, crop.to_output(np.array([960.0, 540.0])))
    image, valid = Crop(-10.0, -10.0, 40.0, 20).apply(np.full((30, 30, 3), 200, np.uint8))
    assert image.shape == (20, 20, 3) and not valid[0, 0] and valid[10, 10]


def test_head_matte_cuts_below_the_neck_and_keeps_hair_beside_the_head():
    person = np.ones((40, 40), np.float32)
    sil = np.zeros((40, 40), bool)
    sil[5:25, 15:25] = True  # a head-and-neck silhouette ending at row 24
    alpha, removed = head_matte(person, sil, reach=3.0, feather=0.5)
    assert alpha[30:].max() == 0  # below the neck's end: torso
    assert alpha[10, 13] == 1  # hair two pixels beside the head
    assert alpha[10, 5] == 0  # too far from the head
    np.testing.assert_allclose(alpha + removed, person)
