"""`nerf-edu poses` (nerf_edu.capture): structure from motion on a rendered capture whose poses
are known, the transforms.json it writes (read back by the loader, held-out views as listed),
the similarity alignment that compares poses, and one-line errors that leave files as they
were. The real fox capture is measured by `nerf-edu bench poses` (minutes, not a test)."""

from __future__ import annotations

import contextlib
import io
import json
import math
from pathlib import Path

import numpy as np
import pytest

from nerf_edu.capture import (
    PosesError,
    align_poses,
    apply_similarity,
    read_ply_points,
    rotation_errors_deg,
    sharpness,
)
from nerf_edu.capture.frames import extract_video_frames
from nerf_edu.capture.poses import choose_aabb_scale, image_pairs, normalising_transform
from nerf_edu.cli import main
from nerf_edu.data import load_transforms

N_VIEWS, SIZE = 24, 256


def _random_rotation(rng) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def _random_poses(rng, n: int) -> np.ndarray:
    c2w = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        c2w[i, :3, :3] = _random_rotation(rng)
        c2w[i, :3, 3] = rng.normal(size=3) * 3
    return c2w


def _similarity(s, rot, t):
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = s * rot, t
    return m


def _snapshot(folder: Path) -> dict:
    """Every file under ``folder`` with its bytes: to check that nothing changed."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file()}


def _run_cli(*argv) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


def _noise_images(folder: Path, n: int, size: int = 96, seed: int = 0) -> list[Path]:
    from PIL import Image

    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    paths = []
    for i in range(n):
        path = folder / f"noise_{i}.png"
        Image.fromarray(rng.integers(0, 256, (size, size, 3), dtype=np.uint8)).save(path)
        paths.append(path)
    return paths


# --- the geometry, without COLMAP -------------------------------------------------------------


def test_align_poses_recovers_a_known_similarity():
    rng = np.random.default_rng(3)
    est = _random_poses(rng, 12)
    rot, s, t = _random_rotation(rng), 2.7, np.array([0.5, -4.0, 9.0])
    ref = apply_similarity(_similarity(s, rot, t), est)
    scale, r, tt = align_poses(est, ref)
    assert scale == pytest.approx(s, rel=1e-9)
    np.testing.assert_allclose(r, rot, atol=1e-9)
    np.testing.assert_allclose(tt, t, atol=1e-9)
    assert rotation_errors_deg(est, ref, r).max() < 1e-6
    # noise on the reference centres: still close, and the rotation errors measure turns
    noisy = ref.copy()
    noisy[:, :3, 3] += rng.normal(size=(12, 3)) * 1e-3
    scale, r, _ = align_poses(est, noisy)
    assert scale == pytest.approx(s, rel=1e-3)
    assert rotation_errors_deg(est, noisy, r).max() < 0.1


def test_rotation_errors_are_the_angle_of_the_relative_turn():
    rng = np.random.default_rng(4)
    ref = _random_poses(rng, 3)
    est = ref.copy()
    angle = math.radians(10.0)
    turn = np.array([[1, 0, 0], [0, math.cos(angle), -math.sin(angle)],
                     [0, math.sin(angle), math.cos(angle)]])
    est[1, :3, :3] = est[1, :3, :3] @ turn
    np.testing.assert_allclose(rotation_errors_deg(est, ref), [0.0, 10.0, 0.0], atol=1e-6)


def test_normalising_transform_puts_up_to_z_centre_at_origin_cameras_at_four():
    from nerf_edu.capture.synthetic import capture_cameras

    truth = capture_cameras(16)  # z up, looking at (0, 0, -0.3)
    rng = np.random.default_rng(5)
    colmap = apply_similarity(_similarity(0.37, _random_rotation(rng), [3.0, 1.0, -2.0]), truth)
    transform, how = normalising_transform(colmap)
    c2w = apply_similarity(transform, colmap)
    assert how == "optical axes"
    assert np.linalg.norm(c2w[:, :3, 3], axis=1).mean() == pytest.approx(4.0)
    up = c2w[:, :3, 1].mean(axis=0)
    assert up[2] / np.linalg.norm(up) == pytest.approx(1.0)
    # the axes meet at the target: every camera looks straight at the origin
    looking = -c2w[:, :3, 2]
    to_origin = -c2w[:, :3, 3] / np.linalg.norm(c2w[:, :3, 3], axis=1, keepdims=True)
    assert np.einsum("ni,ni->n", looking, to_origin).min() > 1 - 1e-9
    # forward-facing: parallel axes do not meet; the sparse points' median is the centre
    forward = np.tile(np.eye(4), (5, 1, 1))
    forward[:, 0, 3] = np.arange(5.0)
    points = rng.normal(size=(100, 3)) * 0.1 + [2.0, 0.0, -5.0]
    transform, how = normalising_transform(forward, points)
    assert how == "sparse points"
    centre = np.median(points, axis=0) @ transform[:3, :3].T + transform[:3, 3]
    np.testing.assert_allclose(centre, 0.0, atol=1e-9)


def test_aabb_scale_is_the_smallest_power_of_two_holding_cameras_and_points():
    c2w = np.tile(np.eye(4), (2, 1, 1))
    c2w[:, :3, 3] = [[2.5, 0, 0], [0, -1, 0]]
    # the box of aabb_scale a reaches a * 0.5 / 0.33 = 1.515 a from the centre
    assert choose_aabb_scale(c2w, None) == 2  # 2.5 <= 3.03
    c2w[0, 0, 3] = 4.0
    assert choose_aabb_scale(c2w, None) == 4  # 4 <= 6.06
    points = np.zeros((100, 3))
    points[:, 0] = np.linspace(0, 40, 100)  # 90 % of them within 36: 32 * 1.515 = 48.5
    assert choose_aabb_scale(c2w, points) == 32


def test_pairs_and_sharpness():
    assert len(image_pairs(30, "exhaustive")) == 30 * 29 // 2
    seq = image_pairs(300, "sequential")
    assert (0, 1) in seq and (0, 10) in seq and (0, 16) in seq and (0, 11) not in seq
    assert (0, 299) in seq  # key images close the loop
    rng = np.random.default_rng(0)
    sharp = rng.integers(0, 256, (64, 64, 3)).astype(np.uint8)
    blurred = ((sharp[:-1].astype(int) + sharp[1:]) // 2).astype(np.uint8)
    assert sharpness(sharp) > 2 * sharpness(blurred)


# --- a rendered capture through COLMAP -----------------------------------------------------


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    """24 rendered views of a textured table top (true poses known) and 2 images of noise
    that match nothing."""
    pytest.importorskip("pycolmap", reason="the capture extra (pip install -e '.[capture]')")
    from nerf_edu.capture.synthetic import synthetic_capture

    folder = tmp_path_factory.mktemp("capture") / "photos"
    c2w = synthetic_capture(folder, n_views=N_VIEWS, size=SIZE)
    _noise_images(folder, 2, size=SIZE)
    return folder, c2w


@pytest.fixture(scope="module")
def posed(capture, tmp_path_factory):
    folder, c2w = capture
    out = tmp_path_factory.mktemp("posed") / "dataset"
    code, stdout, stderr = _run_cli("poses", folder, "--out", out)
    assert code == 0, stderr
    return out, json.loads((out / "transforms.json").read_text()), stdout


def test_poses_of_a_rendered_capture_match_the_truth(capture, posed):
    folder, truth = capture
    out, doc, stdout = posed
    names = [Path(f["file_path"]).name for f in doc["frames"]]
    views = [n for n in names if n.startswith("view_")]
    assert len(views) >= 0.9 * N_VIEWS
    assert "registered" in stdout and "mean reprojection error" in stdout
    true = truth[[int(n[5:8]) for n in views]]
    est = np.array([f["transform_matrix"] for f in doc["frames"]
                    if Path(f["file_path"]).name in views])
    scale, rot, t = align_poses(est, true)
    err = rotation_errors_deg(est, true, rot)
    centres = scale * est[:, :3, 3] @ rot.T + t
    centre_err = np.linalg.norm(centres - true[:, :3, 3], axis=1)
    assert np.median(err) < 1.0 and err.max() < 3.0, err
    assert np.median(centre_err) < 0.05 * 4.0, centre_err  # cameras 4 units away
    # the shared camera: the renderer's focal length, no distortion to speak of
    focal = 0.5 * SIZE / math.tan(0.5 * 0.6911112070083618)
    assert doc["fl_x"] == pytest.approx(focal, rel=0.03)
    assert doc["fl_y"] == pytest.approx(focal, rel=0.03)
    assert (doc["w"], doc["h"], doc["camera_model"]) == (SIZE, SIZE, "OPENCV")
    assert abs(doc["k1"]) < 0.1 and abs(doc["p1"]) < 0.01
    assert abs(doc["cx"] - SIZE / 2) < 4 and abs(doc["cy"] - SIZE / 2) < 4
    # the model agrees with its strongly matched pairs (else mapping would have run again)
    check = doc["colmap"]["pair_check"]
    assert check["inconsistent"] <= check["max_inconsistent"] and check["attempts"] == 1
    # the noise images are listed as unregistered
    assert set(doc["unregistered"]) <= {"images/noise_0.png", "images/noise_1.png"}
    assert len(doc["unregistered"]) + len(doc["frames"]) == N_VIEWS + 2


def test_the_written_frame_is_instant_ngps(posed):
    out, doc, _ = posed
    c2w = np.array([f["transform_matrix"] for f in doc["frames"]])
    assert np.linalg.norm(c2w[:, :3, 3], axis=1).mean() == pytest.approx(4.0, rel=1e-6)
    up = c2w[:, :3, 1].mean(axis=0)
    assert up[2] / np.linalg.norm(up) > 0.99
    points, colors = read_ply_points(out / "sparse_points.ply")
    assert len(points) == doc["colmap"]["points3D"] > 100 and colors.dtype == np.uint8
    # the scene (the table top and its objects) lies around the origin, inside the box
    assert np.median(np.abs(points).max(axis=1)) < 1.5
    assert doc["aabb_scale"] in (1, 2, 4, 8, 16, 32, 64, 128)
    assert doc["aabb_scale"] == choose_aabb_scale(c2w, points)
    # the recorded similarity maps COLMAP's model onto the file's poses
    import pycolmap

    rec = pycolmap.Reconstruction(str(out / doc["colmap"]["sparse_model"]))
    transform = np.array(doc["colmap"]["world_from_colmap"])
    xyz = np.array([p.xyz for p in rec.points3D.values()])
    np.testing.assert_allclose(np.sort(xyz @ transform[:3, :3].T + transform[:3, 3], axis=0),
                               np.sort(points, axis=0), atol=1e-4)
    assert doc["colmap"]["registered"] == len(doc["frames"]) == rec.num_reg_images()
    assert doc["colmap"]["mean_reprojection_error_px"] < 1.0
    assert set(doc["colmap"]["seconds"]) == {"frames", "features", "matching", "mapping",
                                             "writing"}
    assert (out / "cameras.png").stat().st_size > 10_000
    assert not any(p.name.startswith(".") for p in out.parent.iterdir())  # no temp folder left
    assert not (out / "colmap" / "database.db").exists()
    assert all(f["sharpness"] > 0 for f in doc["frames"])


def test_the_loader_reads_it_with_the_listed_held_out_views(posed):
    out, doc, _ = posed
    data = load_transforms(out)
    assert data.form == "ngp" and data.aabb_scale == doc["aabb_scale"]
    for split in ("train", "val", "test"):
        listed = [out / name for name in doc[f"{split}_filenames"]]
        assert data.splits[split].files == [p.resolve() for p in listed], split
    held = set(doc["val_filenames"]) | set(doc["test_filenames"])
    assert held and not held & set(doc["train_filenames"])
    assert len(doc["train_filenames"]) + len(held) == len(doc["frames"])
    assert data.train.camera.fx == pytest.approx(doc["fl_x"])


def test_a_video_gives_its_sharpest_frames_and_their_poses(capture, tmp_path):
    """The rendered views as a video, each followed by a blurred copy: taking one frame per
    window of two keeps the sharp ones, and they register."""
    cv2 = pytest.importorskip("cv2", reason="reading videos needs OpenCV (the track extra)")
    from PIL import Image

    folder, _ = capture
    video = tmp_path / "walk.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (SIZE, SIZE))
    writer.set(cv2.VIDEOWRITER_PROP_QUALITY, 100)
    for i in range(N_VIEWS):
        rgb = np.asarray(Image.open(folder / f"view_{i:03d}.png").convert("RGB"))
        blurred = cv2.GaussianBlur(rgb, (9, 9), 3.0)
        for frame in (rgb, blurred) if i % 2 else (blurred, rgb):
            writer.write(np.ascontiguousarray(frame[..., ::-1]))
    writer.release()
    out = tmp_path / "from-video"
    code, _, stderr = _run_cli("poses", video, "--out", out, "--frames", N_VIEWS)
    assert code == 0, stderr
    doc = json.loads((out / "transforms.json").read_text())
    frames = {f["file_path"]: f for f in doc["frames"]}
    assert len(frames) >= 0.9 * N_VIEWS
    picked = sorted(f["video_frame"] for f in frames.values())
    assert all(p == 2 * (p // 2) + 1 - (p // 2) % 2 for p in picked), picked  # the sharp copy
    assert len(list((out / "images").glob("frame_*.jpg"))) == N_VIEWS
    load_transforms(out)


def test_video_windows_pick_the_sharpest_frame(tmp_path):
    class Source:  # what open_frames returns, for three windows of three frames
        path, fps = tmp_path / "v.mp4", 30.0

        def __len__(self):
            return 9

        def __iter__(self):
            rng = np.random.default_rng(1)
            for i in range(9):
                img = rng.integers(0, 256, (32, 32, 3)).astype(np.uint8)
                if i not in (1, 5, 6):  # flatten all but one frame per window
                    img = (img // 8 + 100).astype(np.uint8)
                yield i, img

    (tmp_path / "images").mkdir()
    shots = extract_video_frames(Source(), 3, tmp_path / "images")
    assert [s.video_frame for s in shots] == [1, 5, 6]
    assert [s.name for s in shots] == ["frame_00001.jpg", "frame_00002.jpg", "frame_00003.jpg"]
    assert shots[1].time == pytest.approx(5 / 30)


# --- one-line errors that leave everything as it was ---------------------------------------


def _assert_one_line(stderr: str, *parts: str) -> None:
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in stderr, stderr
    for part in parts:
        assert part in lines[0], lines[0]


def test_too_few_images(tmp_path):
    photos = tmp_path / "photos"
    _noise_images(photos, 2)
    before = _snapshot(tmp_path)
    code, _, stderr = _run_cli("poses", photos, "--out", tmp_path / "ds")
    assert code == 2
    _assert_one_line(stderr, "2 image file(s), need at least 3", "add photos")
    code, _, stderr = _run_cli("poses", photos, "--out", tmp_path / "ds", "--min-images", "1")
    assert code == 2 and "--min-images: must be a whole number >= 3" in stderr
    assert _snapshot(tmp_path) == before and not (tmp_path / "ds").exists()


def test_images_that_do_not_overlap(tmp_path):
    pytest.importorskip("pycolmap")
    photos = tmp_path / "photos"
    _noise_images(photos, 4)
    before = _snapshot(tmp_path)
    code, _, stderr = _run_cli("poses", photos, "--out", tmp_path / "ds")
    assert code == 2
    _assert_one_line(stderr, "only 0 of 4 images registered", "overlap", "more photos")
    assert _snapshot(tmp_path) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["photos"]  # no temporary folder


def test_too_few_registered_is_an_error_above_the_threshold(capture, tmp_path):
    folder, _ = capture  # 24 views and 2 images of noise: 24 of 26 register (92 %)
    code, _, stderr = _run_cli("poses", folder, "--out", tmp_path / "ds",
                               "--min-registered", "100%")
    assert code == 2
    _assert_one_line(stderr, "of 26 images registered", "below --min-registered 100 %")
    assert not (tmp_path / "ds").exists() and list(tmp_path.iterdir()) == []


def test_an_unreadable_video(tmp_path):
    pytest.importorskip("cv2", reason="reading videos needs OpenCV (the track extra)")
    bad = tmp_path / "broken.mp4"
    bad.write_bytes(b"\x00not a video" * 100)
    code, _, stderr = _run_cli("poses", bad, "--out", tmp_path / "ds")
    assert code == 2
    _assert_one_line(stderr, "broken.mp4", "cannot decode", "re-encode")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["broken.mp4"]
    code, _, stderr = _run_cli("poses", tmp_path / "nothing.mov", "--out", tmp_path / "ds")
    assert code == 2
    _assert_one_line(stderr, "nothing.mov: not found")


@pytest.mark.parametrize("content", ["transforms.json", "images", "notes.txt"])
def test_an_out_folder_that_holds_something_is_refused_untouched(tmp_path, content):
    photos = tmp_path / "photos"
    _noise_images(photos, 3)
    out = tmp_path / "ds"
    out.mkdir()
    if content == "images":
        (out / "images").mkdir()
        (out / "images" / "a.jpg").write_bytes(b"mine")
    else:
        (out / content).write_text('{"frames": []}')
    before = _snapshot(tmp_path)
    code, _, stderr = _run_cli("poses", photos, "--out", out)
    assert code == 2
    expected = "is not empty" if content == "notes.txt" else "already holds a dataset"
    _assert_one_line(stderr, f"--out: '{out}'", expected, "new or empty folder")
    assert _snapshot(tmp_path) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds", "photos"]


def test_an_out_folder_inside_the_photos_is_refused(tmp_path):
    photos = tmp_path / "photos"
    _noise_images(photos, 3)
    before = _snapshot(tmp_path)
    for out in (photos / "dataset", photos, photos / "a" / "b"):
        code, _, stderr = _run_cli("poses", photos, "--out", out)
        assert code == 2
        _assert_one_line(stderr, "--out:", "input folder", "outside it")
    assert _snapshot(tmp_path) == before
    assert sorted(p.name for p in photos.iterdir()) == ["noise_0.png", "noise_1.png",
                                                        "noise_2.png"]


def test_photos_of_different_sizes(tmp_path):
    pytest.importorskip("pycolmap")
    photos = tmp_path / "photos"
    _noise_images(photos, 3, size=64)
    from PIL import Image

    Image.new("RGB", (80, 64)).save(photos / "wide.png")
    code, _, stderr = _run_cli("poses", photos, "--out", tmp_path / "ds")
    assert code == 2
    _assert_one_line(stderr, "wide.png: 80x64 px", "one image size")
    assert not (tmp_path / "ds").exists()


def test_missing_pycolmap_says_how_to_install(tmp_path, monkeypatch):
    import sys

    photos = tmp_path / "photos"
    _noise_images(photos, 3)
    monkeypatch.setitem(sys.modules, "pycolmap", None)  # import pycolmap -> ImportError
    code, _, stderr = _run_cli("poses", photos, "--out", tmp_path / "ds")
    assert code == 2
    _assert_one_line(stderr, "pycolmap", 'pip install -e ".[capture]"')
    assert not (tmp_path / "ds").exists()


def test_the_loader_checks_split_lists(tmp_path):
    from PIL import Image

    from nerf_edu.data import DatasetError

    (tmp_path / "images").mkdir()
    frames = []
    for i in range(5):
        Image.new("RGB", (8, 6)).save(tmp_path / "images" / f"{i}.png")
        frames.append({"file_path": f"images/{i}.png", "transform_matrix": np.eye(4).tolist()})
    base = {"fl_x": 5.0, "w": 8, "h": 6, "frames": frames}

    def load(**lists):
        (tmp_path / "transforms.json").write_text(json.dumps({**base, **lists}))
        return load_transforms(tmp_path)

    data = load(train_filenames=["images/0.png", "./images/2.png"],
                val_filenames=["images/4.png"])
    assert [f.name for f in data.train.files] == ["0.png", "2.png"]
    assert [f.name for f in data.val.files] == [f.name for f in data.test.files] == ["4.png"]
    with pytest.raises(DatasetError, match=r"test_filenames\[0\]: 'images/9.png' is no frame"):
        load(train_filenames=["images/0.png"], test_filenames=["images/9.png"])
    with pytest.raises(DatasetError, match="also in train_filenames"):
        load(train_filenames=["images/0.png"], test_filenames=["images/0.png"])
    with pytest.raises(DatasetError, match="without val_filenames"):
        load(train_filenames=["images/0.png"])
    with pytest.raises(DatasetError, match="expected a list of file paths"):
        load(train_filenames="images/0.png", val_filenames=["images/1.png"])


def test_the_library_takes_a_folder_or_an_opened_video(tmp_path):
    from nerf_edu.capture import estimate_poses

    video = tmp_path / "walk.mp4"
    video.write_bytes(b"x")
    with pytest.raises(PosesError, match="open a video with nerf_edu.track.open_frames"):
        estimate_poses(video, tmp_path / "ds")
    with pytest.raises(ValueError, match="matcher: unknown 'vocab'"):
        estimate_poses(tmp_path, tmp_path / "ds", matcher="vocab")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["walk.mp4"]


def test_photos_are_copied_upright(tmp_path):
    """A phone's portrait photo stored landscape with an EXIF orientation tag is written
    turned (COLMAP and the loader read the stored pixels); others are copied byte for byte."""
    from PIL import Image

    from nerf_edu.capture.frames import copy_photos

    src = tmp_path / "in"
    src.mkdir()
    stored = np.zeros((20, 30, 3), np.uint8)
    stored[:, :10] = 255  # a white band on the left of the stored pixels
    img = Image.fromarray(stored)
    exif = img.getexif()
    exif[0x0112] = 6  # "rotate 90° clockwise to display"
    img.save(src / "portrait.jpg", quality=95, exif=exif.tobytes())
    Image.fromarray(np.rot90(stored, -1).copy()).save(src / "plain.png")
    out = tmp_path / "images"
    out.mkdir()
    shots = copy_photos([src / "plain.png", src / "portrait.jpg"], out)
    assert [s.name for s in shots] == ["plain.png", "portrait.jpg"]
    assert (out / "plain.png").read_bytes() == (src / "plain.png").read_bytes()
    with Image.open(out / "portrait.jpg") as turned:
        assert turned.size == (20, 30) and turned.getexif().get(0x0112, 1) == 1
        top = np.asarray(turned.convert("L"))[:5].mean()  # the band is now on top
    assert top > 200
