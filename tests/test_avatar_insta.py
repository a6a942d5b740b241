"""INSTA layout: write the built-in sequence, read it back exactly; bad input gets one-line
errors naming file and field."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from PIL import Image

from nerf_edu.avatar.head import make_head
from nerf_edu.avatar.insta import load_insta, read_obj
from nerf_edu.avatar.scene import make_head_scene
from nerf_edu.avatar.sequence import random_sequence
from nerf_edu.data.errors import DatasetError


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("head")
    return make_head_scene(root, size=24, n_frames=8, n_test=3, n_val=2, subdivisions=3,
                           show_progress=False)


def test_round_trip(scene):
    head = make_head(0, subdivisions=3)
    motion = random_sequence(8, 16, seed=0)
    train, test, val = (load_insta(scene, s) for s in ("train", "test", "val"))
    assert (len(train), len(test), len(val)) == (5, 3, 2)
    assert test.frame_ids.tolist() == [5, 6, 7] and val.frame_ids.tolist() == [5, 6]
    meta = json.loads((scene / "transforms_train.json").read_text())
    for key in ("w", "h", "cx", "cy", "fl_x", "fl_y", "camera_angle_x", "camera_angle_y",
                "x_fov", "y_fov", "integer_depth_scale"):
        assert key in meta
    assert meta["x_fov"] == pytest.approx(np.degrees(meta["camera_angle_x"]))
    assert train.intrinsics.fx == pytest.approx(meta["fl_x"])
    np.testing.assert_allclose(train.expressions, motion.expressions[:5], atol=1e-7)
    np.testing.assert_allclose(train.canonical, head.vertices, atol=1e-7)
    assert np.array_equal(train.triangles, head.triangles)
    from nerf_edu.avatar.head import euler_rotation

    want = head.posed(motion.expressions[6], euler_rotation(motion.rotations[6]),
                      motion.translations[6])
    np.testing.assert_allclose(test.vertices[1], want, atol=1e-7)
    # Depth (mm in the PNG) agrees with the distance of the mesh from the camera.
    inside = train.alpha[0] == 1
    z_cam = train.c2w[0][2, 3] - train.depth[0][inside]
    assert inside.any() and np.all(np.abs(z_cam) < 0.2)
    assert train.seg is not None and set(np.unique(train.seg[0])) <= set(range(8))
    assert np.array_equal(train.seg[0] == 0, train.alpha[0] == 0)


def _copy(scene, tmp_path):
    dst = tmp_path / "s"
    shutil.copytree(scene, dst)
    return dst


def _edit(path, fn):
    meta = json.loads(path.read_text())
    fn(meta)
    path.write_text(json.dumps(meta))


@pytest.mark.parametrize("case, match", [
    ("missing_key", r"transforms_train.json: frames\[0\].mesh_path: missing"),
    ("nan_matrix", r"frames\[1\].transform_matrix: contains NaN"),
    ("not_rigid", r"frames\[1\].transform_matrix: not a rigid transform"),
    ("no_focal", r"fl_x: no focal length"),
    ("bad_json", r"transforms_train.json: not valid JSON"),
    ("wrong_size", r"frames\[0\].file_path: .* is 10x10 but w x h is 24x24"),
    ("missing_image", r"frames\[0\].file_path: .* does not exist"),
    ("short_exp", r"frames\[0\].exp_path: .* has 3 finite coefficients, 16 are needed"),
    ("topology", r"frames\[0\].mesh_path: .* canonical topology"),
    ("no_canonical", r"canonical.obj: not found"),
])
def test_bad_input(scene, tmp_path, case, match):
    root = _copy(scene, tmp_path)
    tj = root / "transforms_train.json"
    if case == "missing_key":
        _edit(tj, lambda m: m["frames"][0].pop("mesh_path"))
    elif case == "nan_matrix":
        _edit(tj, lambda m: m["frames"][1]["transform_matrix"][0].__setitem__(0, float("nan")))
    elif case == "not_rigid":
        _edit(tj, lambda m: m["frames"][1]["transform_matrix"][0].__setitem__(0, 2.0))
    elif case == "no_focal":
        _edit(tj, lambda m: [m.pop(k) for k in ("fl_x", "fl_y", "camera_angle_x",
                                                "camera_angle_y", "x_fov", "y_fov")])
    elif case == "bad_json":
        tj.write_text("{ not json")
    elif case == "wrong_size":
        Image.new("RGBA", (10, 10)).save(root / "images" / "00000.png")
    elif case == "missing_image":
        (root / "images" / "00000.png").unlink()
    elif case == "short_exp":
        (root / "flame" / "exp" / "00000.txt").write_text("0.1 0.2 0.3\n")
    elif case == "topology":
        (root / "meshes" / "00000.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    elif case == "no_canonical":
        (root / "canonical.obj").unlink()
    with pytest.raises(DatasetError, match=match) as info:
        load_insta(root, "train")
    assert "\n" not in str(info.value)


def test_read_obj_general_forms(tmp_path):
    p = tmp_path / "m.obj"
    p.write_text("# comment\nv 0 0 0\nv 1 0 0\nvt 0 0\nv 0 1 0\nv 1 1 0\n"
                 "f 1/1/1 2/1/1 4/1/1 3/1/1\nf -1 -2 -3\n")
    v, f = read_obj(p)
    assert v.shape == (4, 3) and f.tolist() == [[0, 1, 3], [0, 3, 2], [3, 2, 1]]
    p.write_text("v 0 0 0\nf 1 2 x\n")
    with pytest.raises(DatasetError, match="line 2"):
        read_obj(p)


def test_ict_scene(shared_data, tmp_path):
    from nerf_edu.avatar.ict import make_ict_scene

    root = make_ict_scene(tmp_path / "ict", shared_data / "ict_face" / "ict_face_model.npz",
                          size=16, n_frames=5, n_test=2, n_val=1, show_progress=False)
    train = load_insta(root, "train")
    assert len(train) == 3 and train.alpha.max() == 1
    assert train.vertices.shape[1] == len(train.canonical)
    lo, hi = train.aabb(0.0)
    assert 0.15 < (hi - lo).max() < 0.5  # metres: a head, not centimetres


def test_open_reads_no_frame_until_asked(scene, tmp_path):
    """open_insta checks the small things at once and each frame's files on first use: a
    broken image is only found when its frame is read, with the loader's message."""
    from nerf_edu.avatar.insta import open_insta

    root = _copy(scene, tmp_path)
    (root / "images" / "00003.png").write_bytes(b"\x89PNG\r\n\x1a\nnot a png")
    frames = open_insta(root, "train")
    assert len(frames) == 5 and frames.n_read == 0
    eager = load_insta(scene, "train")
    f0 = frames.frame(0)
    assert frames.n_read == 1 and frames.frame(0) is f0  # read once, kept
    assert f0.image.dtype == np.uint8 and f0.alpha.dtype == np.uint8
    assert f0.vertices.dtype == np.float32
    np.testing.assert_allclose(f0.image / 255, eager.images[0], atol=1e-7)
    np.testing.assert_allclose(f0.vertices, eager.vertices[0], atol=1e-7)
    np.testing.assert_array_equal(frames.c2w, eager.c2w)
    with pytest.raises(DatasetError, match=r"transforms_train.json: frames\[3\].file_path"):
        frames.frame(3)
    assert frames.nbytes == f0.nbytes


def test_background_reads_report_the_first_error(scene, tmp_path):
    from nerf_edu.avatar.insta import open_insta

    root = _copy(scene, tmp_path)
    (root / "meshes" / "00004.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    frames = open_insta(root, "train", load_depth=False, load_seg=False)
    frames.prefetch(workers=2)
    with pytest.raises(DatasetError, match="00004.obj"):
        frames.wait()
    with pytest.raises(DatasetError, match="00004.obj"):
        frames.check()
    assert frames.n_read == 4  # the others were read
    frames.close()


def test_subset_and_concat_keep_frame_order(scene):
    from nerf_edu.avatar.insta import InstaFrames, open_insta

    parts = [open_insta(scene, s, load_depth=False, load_seg=False)
             for s in ("train", "val", "test")]
    every = InstaFrames.concat(parts, "all")
    assert every.frame_ids.tolist() == list(range(8))  # val repeats test frames: once each
    sub = every.subset([6, 1], split="two")
    assert sub.frame_ids.tolist() == [6, 1] and sub.split == "two" and sub.n_read == 0
    np.testing.assert_array_equal(sub.frame(0).image, parts[2].frame(1).image)
    np.testing.assert_array_equal(sub.c2w[1], parts[0].c2w[1])
