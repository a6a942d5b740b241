"""Bad input, systematically: malformed datasets of the three forms (Blender, instant-ngp /
nerfstudio, INSTA) and absurd command-line options.

Every case builds a broken copy of a valid dataset (or a bad command line) and runs the real CLI
in-process through :func:`nerf_edu.cli.main`. Each must exit with status 2 and print ONE line on
stderr, ``nerf-edu: error: ...``, that names the file (when there is one), the field, and the fix
(a verb after a ``;``), without a traceback; and nothing on disk may change: the run folder
``--out`` already holds an unrelated ``notes.txt``, and a snapshot (names and bytes) of
everything under the case's folder (datasets, run folder, working folder) is compared before and
after. Cases marked ``loader`` break a file the trainer never reads (depth, segmentation), so
they call :func:`nerf_edu.avatar.insta.load_insta` directly.

The table (:data:`CASES`) lists each case with the message it must get, so it doubles as the
documentation of the messages.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from nerf_edu.cli import main

SHARED_FOX = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "fox"

#: The fastest run of each trainer, so that a case that wrongly succeeds fails fast.
FAST = {
    "nerf": ["--device", "cpu", "--steps", "1", "--batch-rays", "8", "--n-coarse", "4",
             "--n-fine", "0", "--width", "8", "--eval-views", "1"],
    "avatar": ["--device", "cpu", "--steps", "1", "--batch-rays", "8", "--n-samples", "4"],
}
#: Verbs that tell the user what to do; the fix is the clause after a ';' that uses one.
FIX_VERBS = ("add", "write", "fix", "remove", "rename", "replace", "resize", "move", "pass",
             "point", "use", "drop", "choose", "correct", "give", "train", "check", "lower",
             "make", "list", "set", "run", "save", "delete", "convert", "rewrite", "restore",
             "start", "raise", "see")
FIX = re.compile(r";[^;]*\b(" + "|".join(FIX_VERBS) + r")\b")


# --------------------------------------------------------------------------------------------
# Valid datasets, once per module
# --------------------------------------------------------------------------------------------


def make_sources(base: Path) -> dict[str, Path]:
    """One valid dataset of each form under ``base``: ``blender`` (the built-in ``shapes`` scene,
    16 px, split files), ``ngp`` (the same scene as one instant-ngp transforms.json with
    fl_x/fl_y/cx/cy, w/h, distortion and aabb_scale) and ``insta`` (the built-in head, 16 px,
    6 frames: 4 train, 2 test)."""
    from nerf_edu.avatar.scene import make_head_scene
    from nerf_edu.data import write_scene

    blender = write_scene("shapes", base / "blender", size=16, n_train=3, n_val=1, n_test=1)
    src = write_scene("shapes", base / "ngp-src", size=16, n_train=6, n_val=1, n_test=1)
    meta = json.loads((src / "transforms_train.json").read_text())
    ngp = base / "ngp"
    (ngp / "images").mkdir(parents=True)
    focal = 0.5 * 16 / math.tan(0.5 * meta["camera_angle_x"])
    frames = []
    for i, frame in enumerate(meta["frames"]):
        shutil.copy(src / f"{frame['file_path']}.png", ngp / "images" / f"{i:04d}.png")
        frames.append({"file_path": f"images/{i:04d}.png",
                       "transform_matrix": frame["transform_matrix"]})
    doc = {"fl_x": focal, "fl_y": focal, "cx": 8.0, "cy": 8.0, "w": 16, "h": 16, "k1": 0.01,
           "k2": 0.0, "p1": 0.0, "p2": 0.0, "aabb_scale": 1, "frames": frames}
    (ngp / "transforms.json").write_text(json.dumps(doc, indent=1))
    shutil.rmtree(src)
    insta = make_head_scene(base / "insta", size=16, n_frames=6, n_test=2, n_val=1,
                            subdivisions=3, show_progress=False)
    return {"blender": blender, "ngp": ngp, "insta": insta}


@pytest.fixture(scope="module")
def sources(tmp_path_factory) -> dict[str, Path]:
    return make_sources(tmp_path_factory.mktemp("sources"))


@pytest.fixture(autouse=True)
def _isolated(tmp_path_factory, monkeypatch):
    """Built-in scenes go to a private cache, never ~/.cache."""
    monkeypatch.setenv("NERF_EDU_CACHE", str(tmp_path_factory.getbasetemp() / "cache"))


# --------------------------------------------------------------------------------------------
# What a case can do
# --------------------------------------------------------------------------------------------


class Ctx:
    """A case's folder: broken copies of the datasets (``data``), the run folder ``out`` that
    already holds ``notes.txt``, and the working folder ``cwd``."""

    def __init__(self, base: Path, sources: dict[str, Path]):
        self.base, self.sources, self.copies = base, sources, {}
        self.out = base / "out"
        self.out.mkdir(parents=True)
        (self.out / "notes.txt").write_text("my notes: keep me\n")
        self.cwd = base / "cwd"
        self.cwd.mkdir()

    def data(self, form: str) -> Path:
        if form not in self.copies:
            self.copies[form] = Path(shutil.copytree(self.sources[form], self.base / form))
        return self.copies[form]

    def train(self, form: str, *extra: str, trainer: str | None = None) -> list[str]:
        """`nerf-edu train` on this case's copy of ``form`` into ``out``, fastest settings."""
        trainer = trainer or ("avatar" if form == "insta" else "nerf")
        return ["train", "--data", str(self.data(form)), "--out", str(self.out),
                *FAST[trainer], *extra]


def edit_json(path: Path, change: Callable[[dict], object]) -> None:
    doc = json.loads(path.read_text())
    change(doc)
    path.write_text(json.dumps(doc))


def frame(path: Path, i: int, key: str, value) -> None:
    """Set ``frames[i][key]`` of the transforms file ``path`` (None: delete the key)."""
    def change(doc):
        if value is None:
            doc["frames"][i].pop(key)
        else:
            doc["frames"][i][key] = value
    edit_json(path, change)


def rename_key(path: Path, old: str, new: str, i: int | None = None) -> None:
    def change(doc):
        obj = doc if i is None else doc["frames"][i]
        obj[new] = obj.pop(old)
    edit_json(path, change)


def top(path: Path, key: str, value) -> None:
    def change(doc):
        if value is None:
            doc.pop(key)
        else:
            doc[key] = value
    edit_json(path, change)


def truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


SINGULAR = [[1, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 4], [0, 0, 0, 1]]
NAN_MATRIX = [[float("nan"), 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 4], [0, 0, 0, 1]]
BAD_LAST_ROW = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 4], [0, 0, 1, 1]]


def outside_file(ctx: Ctx, name: str, content: bytes) -> Path:
    path = ctx.base / "elsewhere" / name
    path.parent.mkdir(exist_ok=True)
    path.write_bytes(content)
    return path


def mesh_lines(path: Path) -> tuple[list[str], list[str]]:
    lines = path.read_text().splitlines()
    return [x for x in lines if x.startswith("v ")], [x for x in lines if x.startswith("f ")]


def write_lines(path: Path, lines: list[str]) -> None:
    path.write_text("\n".join(lines) + "\n")


# --------------------------------------------------------------------------------------------
# Blender (transforms_{train,val,test}.json, camera_angle_x, RGBA PNGs)
# --------------------------------------------------------------------------------------------


def b_no_camera_angle(c):
    top(c.data("blender") / "transforms_train.json", "camera_angle_x", None)
    return c.train("blender")


def b_misspelt_camera_angle(c):
    rename_key(c.data("blender") / "transforms_val.json", "camera_angle_x", "camera_angel_x")
    return c.train("blender")


def b_misspelt_matrix(c):
    rename_key(c.data("blender") / "transforms_train.json", "transform_matrix",
               "transform_matrx", i=1)
    return c.train("blender")


def b_angle_string(c):
    top(c.data("blender") / "transforms_train.json", "camera_angle_x", "0.69")
    return c.train("blender")


def b_angle_zero(c):
    top(c.data("blender") / "transforms_test.json", "camera_angle_x", 0)
    return c.train("blender")


def b_angle_nan(c):
    top(c.data("blender") / "transforms_train.json", "camera_angle_x", float("nan"))
    return c.train("blender")


def b_frames_dict(c):
    edit_json(c.data("blender") / "transforms_train.json",
              lambda d: d.__setitem__("frames", {"0": d["frames"][0]}))
    return c.train("blender")


def b_matrix_singular(c):
    frame(c.data("blender") / "transforms_train.json", 2, "transform_matrix", SINGULAR)
    return c.train("blender")


def b_matrix_nan(c):
    frame(c.data("blender") / "transforms_val.json", 0, "transform_matrix", NAN_MATRIX)
    return c.train("blender")


def b_matrix_3x3(c):
    frame(c.data("blender") / "transforms_train.json", 0, "transform_matrix", np.eye(3).tolist())
    return c.train("blender")


def b_matrix_string(c):
    frame(c.data("blender") / "transforms_train.json", 0, "transform_matrix", "identity")
    return c.train("blender")


def b_image_missing_strict(c):
    (c.data("blender") / "train" / "r_1.png").unlink()
    return c.train("blender", "--strict")


def b_split_without_images(c):
    (c.data("blender") / "val" / "r_0.png").unlink()
    return c.train("blender")


def b_image_truncated(c):
    truncate(c.data("blender") / "train" / "r_2.png")
    return c.train("blender")


def b_image_empty(c):
    (c.data("blender") / "test" / "r_0.png").write_bytes(b"")
    return c.train("blender")


def b_image_other_size(c):
    Image.new("RGBA", (8, 8)).save(c.data("blender") / "train" / "r_1.png")
    return c.train("blender")


def b_path_escapes(c):
    root = c.data("blender")
    outside_file(c, "r_0.png", (root / "train" / "r_0.png").read_bytes())
    frame(root / "transforms_train.json", 0, "file_path", "../elsewhere/r_0")
    return c.train("blender")


def b_path_absolute(c):
    root = c.data("blender")
    target = outside_file(c, "abs.png", (root / "train" / "r_0.png").read_bytes())
    frame(root / "transforms_train.json", 1, "file_path", str(target))
    return c.train("blender")


def b_symlink_escapes(c):
    root = c.data("blender")
    target = outside_file(c, "linked.png", (root / "train" / "r_0.png").read_bytes())
    (root / "train" / "r_0.png").unlink()
    (root / "train" / "r_0.png").symlink_to(target)
    return c.train("blender")


def b_invalid_json(c):
    path = c.data("blender") / "transforms_val.json"
    path.write_text(path.read_text().rstrip().rstrip("}") + ",}")
    return c.train("blender")


def b_top_level_list(c):
    (c.data("blender") / "transforms_test.json").write_text("[1, 2, 3]")
    return c.train("blender")


def b_mixed_forms(c):
    top(c.data("blender") / "transforms_val.json", "fl_x", 20.0)
    return c.train("blender")


# --------------------------------------------------------------------------------------------
# instant-ngp / nerfstudio (one transforms.json: fl_x fl_y cx cy, w h, k1 k2 p1 p2, aabb_scale)
# --------------------------------------------------------------------------------------------


def n_fl_string(c):
    top(c.data("ngp") / "transforms.json", "fl_x", "20.5")
    return c.train("ngp")


def n_misspelt_fl(c):
    rename_key(c.data("ngp") / "transforms.json", "fl_x", "fl_X")
    return c.train("ngp")


def n_frame_fl_negative(c):
    frame(c.data("ngp") / "transforms.json", 2, "fl_x", -20.0)
    return c.train("ngp")


def n_wh_mismatch(c):
    edit_json(c.data("ngp") / "transforms.json", lambda d: d.update(w=32, h=32))
    return c.train("ngp")


def n_w_fractional(c):
    top(c.data("ngp") / "transforms.json", "w", 16.5)
    return c.train("ngp")


def n_h_bool(c):
    top(c.data("ngp") / "transforms.json", "h", True)
    return c.train("ngp")


def n_k1_nan(c):
    top(c.data("ngp") / "transforms.json", "k1", float("nan"))
    return c.train("ngp")


def n_cx_infinite(c):
    top(c.data("ngp") / "transforms.json", "cx", float("inf"))
    return c.train("ngp")


def n_aabb_scale_negative(c):
    top(c.data("ngp") / "transforms.json", "aabb_scale", -4)
    return c.train("ngp")


def n_offset_short(c):
    top(c.data("ngp") / "transforms.json", "offset", [0.5, 0.5])
    return c.train("ngp")


def n_path_escapes(c):
    root = c.data("ngp")
    outside_file(c, "0000.png", (root / "images" / "0000.png").read_bytes())
    frame(root / "transforms.json", 3, "file_path", "../elsewhere/0000.png")
    return c.train("ngp")


def n_path_not_string(c):
    frame(c.data("ngp") / "transforms.json", 1, "file_path", 7)
    return c.train("ngp")


def n_no_file_path(c):
    frame(c.data("ngp") / "transforms.json", 4, "file_path", None)
    return c.train("ngp")


def n_frames_empty(c):
    top(c.data("ngp") / "transforms.json", "frames", [])
    return c.train("ngp")


def n_misspelt_frames(c):
    rename_key(c.data("ngp") / "transforms.json", "frames", "frame")
    return c.train("ngp")


def n_too_few_images(c):
    for i in (1, 2, 3, 4):
        (c.data("ngp") / "images" / f"{i:04d}.png").unlink()
    return c.train("ngp")


def n_matrix_last_row(c):
    frame(c.data("ngp") / "transforms.json", 0, "transform_matrix", BAD_LAST_ROW)
    return c.train("ngp")


def n_matrix_reflection(c):
    frame(c.data("ngp") / "transforms.json", 5, "transform_matrix",
          np.diag([1.0, 1.0, -1.0, 1.0]).tolist())
    return c.train("ngp")


def n_image_garbage(c):
    (c.data("ngp") / "images" / "0002.png").write_bytes(b"\x89PNG\r\n\x1a\n not really a png")
    return c.train("ngp")


def n_image_float_tiff(c):
    root = c.data("ngp")
    Image.fromarray(np.full((16, 16), 0.5, np.float32), mode="F").save(
        root / "images" / "0001.tif")
    frame(root / "transforms.json", 1, "file_path", "images/0001.tif")
    return c.train("ngp")


def n_image_other_size(c):
    Image.new("RGB", (12, 16)).save(c.data("ngp") / "images" / "0003.png")
    return c.train("ngp")


def n_not_json(c):
    (c.data("ngp") / "transforms.json").write_text("{'frames': []}")
    return c.train("ngp")


def fox_strict(c):
    if not SHARED_FOX.is_dir():
        pytest.skip(f"fox not found at {SHARED_FOX}")
    return ["train", "--data", str(SHARED_FOX), "--out", str(c.out), *FAST["nerf"],
            "--downscale", "16", "--strict"]


def fox_wh_swapped(c):
    if not SHARED_FOX.is_dir():
        pytest.skip(f"fox not found at {SHARED_FOX}")
    root = Path(shutil.copytree(SHARED_FOX, c.base / "fox"))
    edit_json(root / "transforms.json", lambda d: d.update(w=d["h"], h=d["w"]))
    return ["train", "--data", str(root), "--out", str(c.out), *FAST["nerf"],
            "--downscale", "16"]


# --------------------------------------------------------------------------------------------
# INSTA (transforms_*.json with mesh_path / exp_path / depth_path / seg_mask_path, OBJ meshes,
# expression files, depth, segmentation, canonical.obj)
# --------------------------------------------------------------------------------------------

TRAIN_JSON = "transforms_train.json"
TEST_JSON = "transforms_test.json"


def i_no_w(c):
    top(c.data("insta") / TRAIN_JSON, "w", None)
    return c.train("insta")


def i_w_string(c):
    top(c.data("insta") / TRAIN_JSON, "w", "16")
    return c.train("insta")


def i_fl_negative(c):
    top(c.data("insta") / TEST_JSON, "fl_x", -40.0)
    return c.train("insta")


def i_misspelt_mesh_path(c):
    rename_key(c.data("insta") / TRAIN_JSON, "mesh_path", "mesh_pth", i=2)
    return c.train("insta")


def i_matrix_nan(c):
    frame(c.data("insta") / TRAIN_JSON, 1, "transform_matrix", NAN_MATRIX)
    return c.train("insta")


def i_matrix_singular(c):
    frame(c.data("insta") / TEST_JSON, 0, "transform_matrix", SINGULAR)
    return c.train("insta")


def i_matrix_last_row(c):
    frame(c.data("insta") / TRAIN_JSON, 3, "transform_matrix", BAD_LAST_ROW)
    return c.train("insta")


def i_image_missing(c):
    (c.data("insta") / "images" / "00002.png").unlink()
    return c.train("insta")


def i_image_truncated(c):
    truncate(c.data("insta") / "images" / "00001.png")
    return c.train("insta")


def i_image_garbage(c):
    (c.data("insta") / "images" / "00004.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    return c.train("insta")


def i_image_other_size(c):
    Image.new("RGBA", (20, 16)).save(c.data("insta") / "images" / "00000.png")
    return c.train("insta")


def i_image_float(c):
    root = c.data("insta")
    Image.fromarray(np.full((16, 16), 0.5, np.float32), mode="F").save(
        root / "images" / "00003.tif")
    frame(root / TRAIN_JSON, 3, "file_path", "images/00003.tif")
    return c.train("insta")


def i_mesh_zero_area(c):
    """A tracking collapse: two corners of face 8 at the same place (topology unchanged)."""
    path = c.data("insta") / "meshes" / "00005.obj"
    v, f = mesh_lines(path)
    a, b, _ = (int(x) for x in f[7].split()[1:])
    v[b - 1] = v[a - 1]
    write_lines(path, v + f)
    return c.train("insta")


def i_mesh_missing_vertex(c):
    path = c.data("insta") / "meshes" / "00001.obj"
    v, f = mesh_lines(path)
    f[0] = f"f 1 2 {len(v) + 5}"
    write_lines(path, v + f)
    return c.train("insta")


def i_mesh_extra_vertex(c):
    path = c.data("insta") / "meshes" / "00002.obj"
    v, f = mesh_lines(path)
    write_lines(path, [*v, "v 0 0 0", *f])
    return c.train("insta")


def i_mesh_fewer_triangles(c):
    path = c.data("insta") / "meshes" / "00004.obj"
    v, f = mesh_lines(path)
    write_lines(path, v + f[:-1])
    return c.train("insta")


def i_mesh_nan_vertex(c):
    path = c.data("insta") / "meshes" / "00000.obj"
    v, f = mesh_lines(path)
    v[10] = "v nan 0.0 0.1"
    write_lines(path, v + f)
    return c.train("insta")


def i_mesh_empty(c):
    (c.data("insta") / "meshes" / "00003.obj").write_text("")
    return c.train("insta")


def i_mesh_missing(c):
    (c.data("insta") / "meshes" / "00001.obj").unlink()
    return c.train("insta")


def i_canonical_zero_area(c):
    path = c.data("insta") / "canonical.obj"
    v, f = mesh_lines(path)
    a, b, _ = f[3].split()[1:]
    f[3] = f"f {a} {b} {a}"
    write_lines(path, v + f)
    return c.train("insta")


def i_canonical_missing(c):
    (c.data("insta") / "canonical.obj").unlink()
    return c.train("insta", "--model", "avatar")


def i_canonical_garbage(c):
    (c.data("insta") / "canonical.obj").write_text("hello, I am not a mesh\n")
    return c.train("insta")


def i_exp_short(c):
    (c.data("insta") / "flame" / "exp" / "00002.txt").write_text("0.1 0.2 0.3\n")
    return c.train("insta")


def i_exp_longer_than_others(c):
    path = c.data("insta") / "flame" / "exp" / "00001.txt"
    path.write_text(path.read_text().strip() + " 0.5 0.5 0.5 0.5\n")
    return c.train("insta")


def i_exp_nan(c):
    path = c.data("insta") / "flame" / "exp" / "00003.txt"
    values = path.read_text().split()
    values[4] = "nan"
    path.write_text(" ".join(values) + "\n")
    return c.train("insta")


def i_exp_text(c):
    (c.data("insta") / "flame" / "exp" / "00004.txt").write_text("smile please\n")
    return c.train("insta")


def i_exp_empty(c):
    (c.data("insta") / "flame" / "exp" / "00000.txt").write_text("")
    return c.train("insta")


def i_exp_missing(c):
    (c.data("insta") / "flame" / "exp" / "00005.txt").unlink()
    return c.train("insta")


def i_mesh_path_escapes(c):
    root = c.data("insta")
    outside_file(c, "00000.obj", (root / "meshes" / "00000.obj").read_bytes())
    frame(root / TRAIN_JSON, 0, "mesh_path", "../elsewhere/00000.obj")
    return c.train("insta")


def i_exp_path_absolute(c):
    root = c.data("insta")
    target = outside_file(c, "00001.txt", (root / "flame/exp/00001.txt").read_bytes())
    frame(root / TRAIN_JSON, 1, "exp_path", str(target))
    return c.train("insta")


def i_file_path_escapes(c):
    root = c.data("insta")
    outside_file(c, "00004.png", (root / "images" / "00004.png").read_bytes())
    frame(root / TEST_JSON, 0, "file_path", "../elsewhere/00004.png")
    return c.train("insta")


def i_depth_path_escapes(c):
    frame(c.data("insta") / TRAIN_JSON, 2, "depth_path", "../../../etc/passwd")
    return c.train("insta")


def i_seg_path_escapes(c):
    frame(c.data("insta") / TRAIN_JSON, 0, "seg_mask_path", "/etc/hostname")
    return c.train("insta")


def i_mesh_symlink_escapes(c):
    root = c.data("insta")
    target = outside_file(c, "linked.obj", (root / "meshes" / "00002.obj").read_bytes())
    (root / "meshes" / "00002.obj").unlink()
    (root / "meshes" / "00002.obj").symlink_to(target)
    return c.train("insta")


def i_mesh_path_not_string(c):
    frame(c.data("insta") / TRAIN_JSON, 1, "mesh_path", 5)
    return c.train("insta")


def i_frame_not_object(c):
    edit_json(c.data("insta") / TEST_JSON, lambda d: d["frames"].insert(0, "00004"))
    return c.train("insta")


def i_frames_empty(c):
    top(c.data("insta") / TRAIN_JSON, "frames", [])
    return c.train("insta")


def i_depth_scale_negative(c):
    top(c.data("insta") / TRAIN_JSON, "integer_depth_scale", -0.001)
    return c.train("insta")


def i_no_test_split(c):
    (c.data("insta") / TEST_JSON).unlink()
    return c.train("insta")


def i_invalid_json(c):
    (c.data("insta") / TRAIN_JSON).write_text('{"w": 16, "frames": [')
    return c.train("insta")


# loader-only: the trainer never reads depth or segmentation masks


def load_train(root: Path):
    from nerf_edu.avatar.insta import load_insta

    return load_insta(root, "train")


def l_depth_rgb(c):
    root = c.data("insta")
    Image.new("RGB", (16, 16), (1, 2, 3)).save(root / "depth" / "00001.png")
    return None


def l_depth_other_size(c):
    root = c.data("insta")
    Image.fromarray(np.zeros((8, 16), np.uint16)).save(root / "depth" / "00002.png")
    return None


def l_depth_missing(c):
    (c.data("insta") / "depth" / "00000.png").unlink()
    return None


def l_seg_other_size(c):
    Image.new("RGB", (16, 15)).save(c.data("insta") / "seg_mask" / "00003.png")
    return None


def l_seg_truncated(c):
    truncate(c.data("insta") / "seg_mask" / "00001.png")
    return None


# --------------------------------------------------------------------------------------------
# Command-line options
# --------------------------------------------------------------------------------------------

SPHERE = ["--scene", "sphere", "--scene-size", "8"]


def nerf_opts(*extra):
    def build(c):
        args = [*FAST["nerf"], *SPHERE, *extra]
        for k in range(0, len(extra), 2):  # the given option replaces a FAST one of that name
            if extra[k] in args[: len(args) - len(extra)]:
                j = args.index(extra[k])
                del args[j: j + 2]
        return ["train", "--out", str(c.out), *args]
    return build


def avatar_opts(*extra):
    def build(c):
        fast = list(FAST["avatar"])
        for k in range(0, len(extra), 2):
            if extra[k] in fast:
                j = fast.index(extra[k])
                del fast[j: j + 2]
        return ["train", "--out", str(c.out), *fast, *extra]
    return build


def no_gpu(build):
    def check(c):
        import torch

        if torch.cuda.is_available():
            pytest.skip("a GPU is visible: --device cuda is valid here")
        return build(c)
    return check


def c_data_file(c):
    return ["train", "--data", str(c.out / "notes.txt"), "--out", str(c.base / "run"),
            *FAST["nerf"]]


def c_data_missing(c):
    return ["train", "--data", str(c.base / "no-such-folder"), "--out", str(c.out),
            *FAST["nerf"]]


def c_data_empty(c):
    (c.base / "empty").mkdir()
    return ["train", "--data", str(c.base / "empty"), "--out", str(c.out), *FAST["nerf"]]


def c_out_is_file(c):
    return ["train", *FAST["nerf"], *SPHERE, "--out", str(c.out / "notes.txt")]


def c_resume_nothing(c):
    return ["train", *FAST["nerf"], *SPHERE, "--out", str(c.out), "--resume"]


def c_eval_not_run(c):
    return ["eval", str(c.out), "--device", "cpu"]


def c_render_not_run(c):
    return ["render", str(c.out), "--device", "cpu"]


def c_eval_file(c):
    return ["eval", str(c.out / "notes.txt"), "--device", "cpu"]


def c_eval_bad_config(c):
    (c.base / "run").mkdir()
    (c.base / "run" / "config.json").write_text('{"model": "nerf", "steps": ')
    return ["eval", str(c.base / "run"), "--device", "cpu"]


def c_render_reenact_not_insta(c):
    from nerf_edu.avatar.train import AvatarConfig

    run = c.base / "run"
    run.mkdir()
    AvatarConfig(device="cpu").to_json(run / "config.json")
    return ["render", str(run), "--device", "cpu", "--reenact", str(c.data("blender"))]


def c_render_reenact_nerf_run(c):
    from nerf_edu.train import TrainConfig

    run = c.base / "run"
    run.mkdir()
    TrainConfig(device="cpu").to_json(run / "config.json")
    return ["render", str(run), "--device", "cpu", "--reenact", str(c.data("insta"))]


def c_scene_bad_name(c):
    return ["scene", "make", "shapez", "--out", str(c.out / "scene")]


def c_scene_size_zero(c):
    return ["scene", "make", "shapes", "--out", str(c.out / "scene"), "--size", "0"]


def c_scene_size_absurd(c):
    return ["scene", "make", "sphere", "--out", str(c.out / "scene"), "--size", "1000000"]


def c_scene_head_frames(c):
    return ["scene", "make", "head", "--out", str(c.out / "scene"), "--size", "16",
            "--frames", "2"]


def c_scene_out_file(c):
    return ["scene", "make", "sphere", "--out", str(c.out / "notes.txt"), "--size", "8"]


# --------------------------------------------------------------------------------------------
# The table
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Case:
    form: str
    broken: str
    build: Callable[[Ctx], list[str] | None]
    fragments: tuple[str, ...]
    loader: Callable[[Path], object] | None = None  # loader-only cases: what to call


def case(id_: str, form: str, broken: str, build, *fragments: str, loader=None):
    return pytest.param(Case(form, broken, build, fragments, loader), id=id_)


CASES = [
    # Blender
    case("blender-no-camera-angle", "blender", "camera_angle_x removed from transforms_train.json",
         b_no_camera_angle, "transforms_train.json", "camera_angle_x"),
    case("blender-misspelt-camera-angle", "blender", "camera_angle_x misspelt camera_angel_x",
         b_misspelt_camera_angle, "transforms_val.json", "camera_angel_x", "camera_angle_x"),
    case("blender-misspelt-matrix", "blender", "frames[1].transform_matrix misspelt "
         "transform_matrx", b_misspelt_matrix, "transforms_train.json",
         "frames[1].transform_matrix", "transform_matrx"),
    case("blender-angle-string", "blender", 'camera_angle_x is the string "0.69"',
         b_angle_string, "transforms_train.json", "camera_angle_x", "str"),
    case("blender-angle-zero", "blender", "camera_angle_x is 0", b_angle_zero,
         "transforms_test.json", "camera_angle_x"),
    case("blender-angle-nan", "blender", "camera_angle_x is NaN", b_angle_nan,
         "transforms_train.json", "camera_angle_x", "nan"),
    case("blender-frames-dict", "blender", "frames is an object, not a list", b_frames_dict,
         "transforms_train.json", "frames"),
    case("blender-matrix-singular", "blender", "a singular transform_matrix (zero rows)",
         b_matrix_singular, "transforms_train.json", "frames[2].transform_matrix", "det"),
    case("blender-matrix-nan", "blender", "transform_matrix contains NaN", b_matrix_nan,
         "transforms_val.json", "frames[0].transform_matrix", "NaN"),
    case("blender-matrix-3x3", "blender", "transform_matrix is 3x3", b_matrix_3x3,
         "transforms_train.json", "frames[0].transform_matrix", "[3, 3]"),
    case("blender-matrix-string", "blender", 'transform_matrix is "identity"', b_matrix_string,
         "transforms_train.json", "frames[0].transform_matrix"),
    case("blender-image-missing-strict", "blender", "train/r_1.png deleted, --strict",
         b_image_missing_strict, "transforms_train.json", "train/r_1", "--strict"),
    case("blender-split-without-images", "blender", "the only val image deleted",
         b_split_without_images, "transforms_val.json", "frames", "val/r_0"),
    case("blender-image-truncated", "blender", "train/r_2.png cut to half its bytes",
         b_image_truncated, "r_2.png", "frames[2].file_path", "transforms_train.json"),
    case("blender-image-empty", "blender", "test/r_0.png is 0 bytes", b_image_empty,
         "r_0.png", "frames[0].file_path", "transforms_test.json"),
    case("blender-image-other-size", "blender", "train/r_1.png is 8x8 among 16x16 images",
         b_image_other_size, "r_1.png", "8x8", "16x16"),
    case("blender-path-escapes", "blender", "file_path ../elsewhere/r_0 (outside the folder)",
         b_path_escapes, "transforms_train.json", "frames[0].file_path", "--allow-outside-paths"),
    case("blender-path-absolute", "blender", "file_path is an absolute path outside",
         b_path_absolute, "transforms_train.json", "frames[1].file_path",
         "--allow-outside-paths"),
    case("blender-symlink-escapes", "blender", "train/r_0.png is a symlink to a file outside",
         b_symlink_escapes, "transforms_train.json", "frames[0].file_path",
         "--allow-outside-paths"),
    case("blender-invalid-json", "blender", "transforms_val.json has a trailing comma",
         b_invalid_json, "transforms_val.json", "line"),
    case("blender-top-level-list", "blender", "transforms_test.json is a JSON list",
         b_top_level_list, "transforms_test.json", "top level"),
    case("blender-mixed-forms", "blender", "transforms_val.json adds fl_x (instant-ngp form)",
         b_mixed_forms, "transforms_val.json", "fl_x"),
    # instant-ngp / nerfstudio
    case("ngp-fl-string", "ngp", 'fl_x is the string "20.5"', n_fl_string, "transforms.json",
         "fl_x", "str"),
    case("ngp-misspelt-fl", "ngp", "fl_x misspelt fl_X", n_misspelt_fl, "transforms.json",
         "fl_X", "fl_x"),
    case("ngp-frame-fl-negative", "ngp", "frames[2].fl_x = -20 (per-frame override)",
         n_frame_fl_negative, "transforms.json", "frames[2].fl_x"),
    case("ngp-wh-mismatch", "ngp", "w/h say 32x32, images are 16x16", n_wh_mismatch,
         "transforms.json", "w/h", "32x32", "16x16"),
    case("ngp-w-fractional", "ngp", "w = 16.5", n_w_fractional, "transforms.json", "w:", "16.5"),
    case("ngp-h-bool", "ngp", "h = true", n_h_bool, "transforms.json", "h:", "bool"),
    case("ngp-k1-nan", "ngp", "k1 = NaN", n_k1_nan, "transforms.json", "k1"),
    case("ngp-cx-infinite", "ngp", "cx = Infinity", n_cx_infinite, "transforms.json", "cx"),
    case("ngp-aabb-scale-negative", "ngp", "aabb_scale = -4", n_aabb_scale_negative,
         "transforms.json", "aabb_scale"),
    case("ngp-offset-short", "ngp", "offset has 2 numbers", n_offset_short, "transforms.json",
         "offset"),
    case("ngp-path-escapes", "ngp", "file_path ../elsewhere/0000.png", n_path_escapes,
         "transforms.json", "frames[3].file_path", "--allow-outside-paths"),
    case("ngp-path-not-string", "ngp", "file_path is the number 7", n_path_not_string,
         "transforms.json", "frames[1].file_path"),
    case("ngp-no-file-path", "ngp", "frames[4] has no file_path", n_no_file_path,
         "transforms.json", "frames[4].file_path"),
    case("ngp-frames-empty", "ngp", "frames is []", n_frames_empty, "transforms.json", "frames"),
    case("ngp-misspelt-frames", "ngp", "frames misspelt frame", n_misspelt_frames,
         "transforms.json", "frames", "'frame'"),
    case("ngp-too-few-images", "ngp", "4 of 6 images deleted", n_too_few_images,
         "transforms.json", "frames", "images/0001.png"),
    case("ngp-matrix-last-row", "ngp", "transform_matrix last row [0, 0, 1, 1]",
         n_matrix_last_row, "transforms.json", "frames[0].transform_matrix", "last row"),
    case("ngp-matrix-reflection", "ngp", "transform_matrix is a reflection (det -1)",
         n_matrix_reflection, "transforms.json", "frames[5].transform_matrix", "det"),
    case("ngp-image-garbage", "ngp", "images/0002.png is a PNG signature then garbage",
         n_image_garbage, "0002.png", "frames[2].file_path"),
    case("ngp-image-float-tiff", "ngp", "frames[1] is a 32-bit float TIFF (1 channel, mode F)",
         n_image_float_tiff, "0001.tif", "frames[1].file_path"),
    case("ngp-image-other-size", "ngp", "images/0003.png is 12x16 among 16x16",
         n_image_other_size, "0003.png", "12x16"),
    case("ngp-not-json", "ngp", "transforms.json uses single quotes", n_not_json,
         "transforms.json", "JSON"),
    case("fox-strict", "ngp (fox)", "../shared/data/fox with --strict (17 images absent)",
         fox_strict, "fox", "0005.jpg", "--strict"),
    case("fox-wh-swapped", "ngp (fox)", "copy of fox with w and h swapped", fox_wh_swapped,
         "transforms.json", "w/h", "1080x1920"),
    # INSTA
    case("insta-no-w", "insta", "w removed from transforms_train.json", i_no_w,
         TRAIN_JSON, "w:"),
    case("insta-w-string", "insta", 'w is the string "16"', i_w_string, TRAIN_JSON, "w:"),
    case("insta-fl-negative", "insta", "fl_x = -40 in transforms_test.json", i_fl_negative,
         TEST_JSON, "fl_x"),
    case("insta-misspelt-mesh-path", "insta", "frames[2].mesh_path misspelt mesh_pth",
         i_misspelt_mesh_path, TRAIN_JSON, "frames[2].mesh_path", "mesh_pth"),
    case("insta-matrix-nan", "insta", "transform_matrix contains NaN", i_matrix_nan, TRAIN_JSON,
         "frames[1].transform_matrix", "NaN"),
    case("insta-matrix-singular", "insta", "a singular transform_matrix", i_matrix_singular,
         TEST_JSON, "frames[0].transform_matrix"),
    case("insta-matrix-last-row", "insta", "transform_matrix last row [0, 0, 1, 1]",
         i_matrix_last_row, TRAIN_JSON, "frames[3].transform_matrix", "last row"),
    case("insta-image-missing", "insta", "images/00002.png deleted", i_image_missing,
         TRAIN_JSON, "frames[2].file_path", "00002.png"),
    case("insta-image-truncated", "insta", "images/00001.png cut to half", i_image_truncated,
         TRAIN_JSON, "frames[1].file_path", "00001.png"),
    case("insta-image-garbage", "insta", "images/00004.png (test) is garbage", i_image_garbage,
         TEST_JSON, "frames[0].file_path", "00004.png"),
    case("insta-image-other-size", "insta", "images/00000.png is 20x16, w x h 16x16",
         i_image_other_size, TRAIN_JSON, "frames[0].file_path", "20x16"),
    case("insta-image-float", "insta", "frames[3] is a 32-bit float TIFF (mode F)",
         i_image_float, TRAIN_JSON, "frames[3].file_path", "00003.tif"),
    case("insta-mesh-zero-area", "insta", "meshes/00005.obj (test) has a zero-area face",
         i_mesh_zero_area, "00005.obj", "f records", "zero-area"),
    case("insta-mesh-missing-vertex", "insta", "a face of meshes/00001.obj references vertex "
         "V+5", i_mesh_missing_vertex, "00001.obj", "f records"),
    case("insta-mesh-extra-vertex", "insta", "meshes/00002.obj has one vertex more than "
         "canonical.obj", i_mesh_extra_vertex, TRAIN_JSON, "frames[2].mesh_path", "canonical"),
    case("insta-mesh-fewer-triangles", "insta", "meshes/00004.obj (test) lacks its last face",
         i_mesh_fewer_triangles, TEST_JSON, "frames[0].mesh_path", "canonical"),
    case("insta-mesh-nan-vertex", "insta", "a vertex of meshes/00000.obj is NaN",
         i_mesh_nan_vertex, "00000.obj", "v records"),
    case("insta-mesh-empty", "insta", "meshes/00003.obj is empty", i_mesh_empty, "00003.obj"),
    case("insta-mesh-missing", "insta", "meshes/00001.obj deleted", i_mesh_missing, TRAIN_JSON,
         "frames[1].mesh_path", "00001.obj"),
    case("insta-canonical-zero-area", "insta", "canonical.obj has a face a-b-a",
         i_canonical_zero_area, "canonical.obj", "zero-area"),
    case("insta-canonical-missing", "insta", "canonical.obj deleted (--model avatar)",
         i_canonical_missing, "canonical.obj"),
    case("insta-canonical-garbage", "insta", "canonical.obj is a line of text",
         i_canonical_garbage, "canonical.obj"),
    case("insta-exp-short", "insta", "flame/exp/00002.txt has 3 coefficients", i_exp_short,
         TRAIN_JSON, "frames[2].exp_path", "00002.txt", "16"),
    case("insta-exp-longer", "insta", "flame/exp/00001.txt has 4 more than the other frames",
         i_exp_longer_than_others, TRAIN_JSON, "frames[1].exp_path", "20", "16"),
    case("insta-exp-nan", "insta", "coefficient 5 of flame/exp/00003.txt is nan", i_exp_nan,
         TRAIN_JSON, "frames[3].exp_path", "nan"),
    case("insta-exp-text", "insta", 'flame/exp/00004.txt is "smile please"', i_exp_text,
         TEST_JSON, "frames[0].exp_path", "00004.txt"),
    case("insta-exp-empty", "insta", "flame/exp/00000.txt is empty", i_exp_empty, TRAIN_JSON,
         "frames[0].exp_path", "00000.txt"),
    case("insta-exp-missing", "insta", "flame/exp/00005.txt deleted", i_exp_missing, TEST_JSON,
         "frames[1].exp_path", "00005.txt"),
    case("insta-mesh-path-escapes", "insta", "mesh_path ../elsewhere/00000.obj",
         i_mesh_path_escapes, TRAIN_JSON, "frames[0].mesh_path", "outside"),
    case("insta-exp-path-absolute", "insta", "exp_path is an absolute path outside",
         i_exp_path_absolute, TRAIN_JSON, "frames[1].exp_path", "outside"),
    case("insta-file-path-escapes", "insta", "file_path ../elsewhere/00004.png (test)",
         i_file_path_escapes, TEST_JSON, "frames[0].file_path", "outside"),
    case("insta-depth-path-escapes", "insta", "depth_path ../../../etc/passwd",
         i_depth_path_escapes, TRAIN_JSON, "frames[2].depth_path", "outside"),
    case("insta-seg-path-escapes", "insta", "seg_mask_path /etc/hostname",
         i_seg_path_escapes, TRAIN_JSON, "frames[0].seg_mask_path", "outside"),
    case("insta-mesh-symlink-escapes", "insta", "meshes/00002.obj is a symlink to outside",
         i_mesh_symlink_escapes, TRAIN_JSON, "frames[2].mesh_path", "outside"),
    case("insta-mesh-path-not-string", "insta", "mesh_path is the number 5",
         i_mesh_path_not_string, TRAIN_JSON, "frames[1].mesh_path"),
    case("insta-frame-not-object", "insta", 'a frame is the string "00004"',
         i_frame_not_object, TEST_JSON, "frames[0]"),
    case("insta-frames-empty", "insta", "frames is []", i_frames_empty, TRAIN_JSON, "frames"),
    case("insta-depth-scale-negative", "insta", "integer_depth_scale = -0.001",
         i_depth_scale_negative, TRAIN_JSON, "integer_depth_scale"),
    case("insta-no-test-split", "insta", "transforms_test.json deleted", i_no_test_split,
         TEST_JSON),
    case("insta-invalid-json", "insta", "transforms_train.json cut off", i_invalid_json,
         TRAIN_JSON, "JSON"),
    case("insta-depth-rgb", "insta (loader)", "depth/00001.png is 8-bit RGB, not 1 channel",
         l_depth_rgb, TRAIN_JSON, "frames[1].depth_path", "00001.png", loader=load_train),
    case("insta-depth-other-size", "insta (loader)", "depth/00002.png is 16x8",
         l_depth_other_size, TRAIN_JSON, "frames[2].depth_path", loader=load_train),
    case("insta-depth-missing", "insta (loader)", "depth/00000.png deleted", l_depth_missing,
         TRAIN_JSON, "frames[0].depth_path", loader=load_train),
    case("insta-seg-other-size", "insta (loader)", "seg_mask/00003.png is 16x15",
         l_seg_other_size, TRAIN_JSON, "frames[3].seg_mask_path", loader=load_train),
    case("insta-seg-truncated", "insta (loader)", "seg_mask/00001.png cut to half",
         l_seg_truncated, TRAIN_JSON, "frames[1].seg_mask_path", loader=load_train),
    # CLI options
    case("cli-steps-negative", "cli", "train --steps -1 (nerf)", nerf_opts("--steps", "-1"),
         "--steps", "-1"),
    case("cli-steps-negative-avatar", "cli", "train --steps -1 (avatar, the default)",
         avatar_opts("--steps", "-1"), "--steps", "-1"),
    case("cli-steps-1e9", "cli", "train --steps 1e9 (not an integer as written)",
         nerf_opts("--steps", "1e9"), "--steps", "1e9"),
    case("cli-steps-text", "cli", "train --steps many", avatar_opts("--steps", "many"),
         "--steps", "many"),
    case("cli-batch-rays-zero", "cli", "train --batch-rays 0", nerf_opts("--batch-rays", "0"),
         "--batch-rays"),
    case("cli-batch-rays-zero-avatar", "cli", "train --batch-rays 0 (avatar)",
         avatar_opts("--batch-rays", "0"), "--batch-rays"),
    case("cli-lr-nan", "cli", "train --lr nan", nerf_opts("--lr", "nan"), "--lr", "nan"),
    case("cli-lr-negative-avatar", "cli", "train --lr -1 (avatar)", avatar_opts("--lr", "-1"),
         "--lr"),
    case("cli-lr-inf", "cli", "train --lr inf", nerf_opts("--lr", "inf"), "--lr", "inf"),
    case("cli-downscale-zero", "cli", "train --downscale 0", nerf_opts("--downscale", "0"),
         "--downscale"),
    case("cli-downscale-nan", "cli", "train --downscale nan", nerf_opts("--downscale", "nan"),
         "--downscale"),
    case("cli-scene-size-zero", "cli", "train --scene-size 0", nerf_opts("--scene-size", "0"),
         "--scene-size"),
    case("cli-scene-size-zero-avatar", "cli", "train --scene-size 0 (avatar)",
         avatar_opts("--scene-size", "0"), "--scene-size"),
    case("cli-scene-size-absurd", "cli", "train --scene-size 1000000",
         nerf_opts("--scene-size", "1000000"), "--scene-size"),
    case("cli-n-samples-zero", "cli", "train --n-samples 0 (avatar)",
         avatar_opts("--n-samples", "0"), "--n-samples"),
    case("cli-n-samples-nerf", "cli", "train --scene sphere --n-samples 8 (an avatar option)",
         nerf_opts("--n-samples", "8"), "--n-samples"),
    case("cli-eval-every-zero", "cli", "train --eval-every 0", nerf_opts("--eval-every", "0"),
         "--eval-every"),
    case("cli-eval-every-zero-avatar", "cli", "train --eval-every 0 (avatar)",
         avatar_opts("--eval-every", "0"), "--eval-every"),
    case("cli-eval-views-zero", "cli", "train --eval-views 0", nerf_opts("--eval-views", "0"),
         "--eval-views"),
    case("cli-checkpoint-every-zero", "cli", "train --checkpoint-every 0",
         nerf_opts("--checkpoint-every", "0"), "--checkpoint-every"),
    case("cli-n-coarse-two", "cli", "train --n-coarse 2 --n-fine 8",
         nerf_opts("--n-coarse", "2", "--n-fine", "8"), "--n-coarse"),
    case("cli-seed-negative", "cli", "train --seed -1", nerf_opts("--seed", "-1"), "--seed"),
    case("cli-device-tpu", "cli", "train --device tpu", nerf_opts("--device", "tpu"),
         "--device", "tpu"),
    case("cli-device-tpu-avatar", "cli", "train --device tpu (avatar)",
         avatar_opts("--device", "tpu"), "--device", "tpu"),
    case("cli-device-cuda-x", "cli", "train --device cuda:x", nerf_opts("--device", "cuda:x"),
         "--device", "cuda:x"),
    case("cli-device-cuda-no-gpu", "cli", "train --device cuda without a GPU",
         no_gpu(nerf_opts("--device", "cuda")), "device", "cpu"),
    case("cli-device-cuda-no-gpu-avatar", "cli", "train --device cuda without a GPU (avatar, "
         "INSTA folder)", no_gpu(lambda c: c.train("insta", "--device", "cuda")), "device",
         "cpu"),
    case("cli-field-list", "cli", "train --field '[1]'", nerf_opts("--field", "[1]"),
         "--field"),
    case("cli-field-not-json", "cli", "train --field '{encoding'",
         nerf_opts("--field", "{encoding"), "--field"),
    case("cli-field-bad-levels", "cli", "train --model ngp --field "
         "'{\"encoding\": {\"n_levels\": \"x\"}}'",
         nerf_opts("--model", "ngp", "--field", '{"encoding": {"n_levels": "x"}}'),
         "--field", "n_levels"),
    case("cli-model-unknown", "cli", "train --model siren", nerf_opts("--model", "siren"),
         "--model", "siren"),
    case("cli-expression-unknown", "cli", "train --expression smile",
         avatar_opts("--expression", "smile"), "--expression", "smile"),
    case("cli-option-misspelt", "cli", "train --stpes 5", avatar_opts("--stpes", "5"),
         "--stpes", "--steps"),
    case("cli-background-green", "cli", "train --background green",
         nerf_opts("--background", "green"), "--background", "green"),
    case("cli-epsilon-above-one", "cli", "train --model ngp --epsilon 1.5",
         nerf_opts("--model", "ngp", "--epsilon", "1.5"), "--epsilon"),
    case("cli-grid-resolution-zero", "cli", "train --model ngp --grid-resolution 0",
         nerf_opts("--model", "ngp", "--grid-resolution", "0"), "--grid-resolution"),
    case("cli-step-size-negative", "cli", "train --model voxel --step-size -1",
         nerf_opts("--model", "voxel", "--step-size", "-1"), "--step-size"),
    case("cli-scene-frames-two", "cli", "train --scene-frames 2 (avatar)",
         avatar_opts("--scene-frames", "2"), "--scene-frames"),
    case("cli-data-file", "cli", "train --data notes.txt (a file)", c_data_file, "notes.txt",
         "--data"),
    case("cli-data-missing", "cli", "train --data on a missing folder", c_data_missing,
         "no-such-folder", "--data"),
    case("cli-data-empty", "cli", "train --data on an empty folder", c_data_empty, "empty",
         "--data"),
    case("cli-out-is-file", "cli", "train --out notes.txt (a file)", c_out_is_file, "notes.txt",
         "--out"),
    case("cli-resume-nothing", "cli", "train --resume into a folder without a run",
         c_resume_nothing, "out", "--resume"),
    case("cli-eval-not-run", "cli", "eval on a folder that is not a run", c_eval_not_run,
         "out", "config.json"),
    case("cli-render-not-run", "cli", "render on a folder that is not a run",
         c_render_not_run, "out", "config.json"),
    case("cli-eval-file", "cli", "eval on a file", c_eval_file, "notes.txt", "config.json"),
    case("cli-eval-bad-config", "cli", "eval on a run whose config.json is cut off",
         c_eval_bad_config, "config.json", "JSON"),
    case("cli-reenact-not-insta", "cli", "render AVATAR_RUN --reenact BLENDER_FOLDER",
         c_render_reenact_not_insta, "blender", "--reenact"),
    case("cli-reenact-nerf-run", "cli", "render NERF_RUN --reenact INSTA_FOLDER",
         c_render_reenact_nerf_run, "--reenact"),
    case("cli-scene-bad-name", "cli", "scene make shapez", c_scene_bad_name, "shapez"),
    case("cli-scene-size-zero-make", "cli", "scene make shapes --size 0", c_scene_size_zero,
         "--size"),
    case("cli-scene-size-absurd-make", "cli", "scene make sphere --size 1000000",
         c_scene_size_absurd, "--size"),
    case("cli-scene-head-frames", "cli", "scene make head --frames 2", c_scene_head_frames,
         "--frames"),
    case("cli-scene-out-file", "cli", "scene make sphere --out notes.txt (a file)",
         c_scene_out_file, "notes.txt", "--out"),
]


# --------------------------------------------------------------------------------------------
# Running a case
# --------------------------------------------------------------------------------------------


def snapshot(*roots: Path) -> dict[str, bytes]:
    """Every file (and folder) under ``roots``: relative name -> bytes (b'' for folders,
    the target for links), to show that a failure changed nothing."""
    out = {}
    for root in roots:
        for path in sorted(root.rglob("*")):
            key = f"{root.name}/{path.relative_to(root)}"
            if path.is_symlink():
                out[key] = b"-> " + os.readlink(path).encode()
            elif path.is_dir():
                out[key] = b""
            else:
                out[key] = path.read_bytes()
    return out


def run_case(case: Case, base: Path, sources: dict[str, Path], capture) -> str:
    """Build the case under ``base``, run it and assert the contract; returns the message.
    ``capture(argv)`` runs the CLI and returns (exit status, stderr)."""
    from nerf_edu.data import DatasetError

    ctx = Ctx(base, sources)
    argv = case.build(ctx)
    watched = [base] + ([SHARED_FOX] if "fox" in case.form else [])
    before = snapshot(*watched)
    if argv is None:  # loader-only
        with pytest.raises(DatasetError) as info:
            case.loader(ctx.data("insta"))
        message = str(info.value)
    else:
        old = Path.cwd()
        os.chdir(ctx.cwd)
        try:
            code, err = capture(argv)
        finally:
            os.chdir(old)
        lines = err.strip().splitlines()
        assert code == 2, f"exit status {code}, stderr: {err[-2000:]}"
        assert "Traceback" not in err, err
        assert len(lines) == 1, err
        assert lines[0].startswith("nerf-edu: error: "), lines[0]
        message = lines[0].removeprefix("nerf-edu: error: ")
    for fragment in case.fragments:
        assert fragment in message, f"{fragment!r} not in {message!r}"
    assert FIX.search(message), f"no fix (a verb after ';') in {message!r}"
    after = snapshot(*watched)
    assert after.keys() == before.keys(), (sorted(set(after) ^ set(before)))
    assert after == before, [k for k in after if after[k] != before[k]]
    return message


@pytest.mark.parametrize("case", CASES)
def test_bad_input(case, tmp_path, sources, capsys):
    def capture(argv):
        capsys.readouterr()
        code = main(argv)
        return code, capsys.readouterr().err

    run_case(case, tmp_path, sources, capture)


#: Three representative cases through a real process: no traceback text on stderr.
SUBPROCESS = ("blender-image-truncated", "insta-mesh-zero-area", "cli-steps-1e9")


@pytest.mark.parametrize("case", [p for p in CASES if p.id in SUBPROCESS])
def test_bad_input_subprocess(case, tmp_path, sources):
    def capture(argv):
        proc = subprocess.run([sys.executable, "-m", "nerf_edu.cli", *argv], capture_output=True,
                              text=True, timeout=120, env={**os.environ})
        return proc.returncode, proc.stderr

    run_case(case, tmp_path, sources, capture)


# --------------------------------------------------------------------------------------------
# Inputs that look odd but are meant to work
# --------------------------------------------------------------------------------------------


def test_grey_images_are_converted(tmp_path, sources):
    """Grey (L), grey + alpha (LA) and 16-bit grey PNGs are read as RGB / RGBA, in both the
    transforms loader and the INSTA loader (a wrong channel count that has no reading, e.g. a
    1-channel float image or an RGB depth map, is an error: see CASES)."""
    from nerf_edu.avatar.insta import load_insta
    from nerf_edu.data import load_transforms

    root = Path(shutil.copytree(sources["ngp"], tmp_path / "ngp"))
    rgb = np.asarray(Image.open(root / "images" / "0001.png").convert("RGB"))
    grey = rgb.mean(-1).round().astype(np.uint8)
    Image.fromarray(grey, "L").save(root / "images" / "0001.png")
    Image.fromarray(np.stack([grey, np.full_like(grey, 255)], -1), "LA").save(
        root / "images" / "0002.png")
    Image.fromarray(grey.astype(np.uint16) * 257).save(root / "images" / "0003.png")
    data = load_transforms(root)
    for k, expect in ((1, grey), (2, grey), (3, grey)):
        split = next(s for s in data.splits.values() if k in s.indices)
        img = split.images[split.indices.index(k)].numpy()
        np.testing.assert_allclose(img, np.repeat(expect[..., None] / 255, 3, -1), atol=1e-6)

    root = Path(shutil.copytree(sources["insta"], tmp_path / "insta"))
    rgba = np.asarray(Image.open(root / "images" / "00001.png"))
    grey = rgba[..., :3].mean(-1).round().astype(np.uint8)
    Image.fromarray(grey, "L").save(root / "images" / "00001.png")
    Image.fromarray(np.stack([grey, rgba[..., 3]], -1), "LA").save(root / "images" / "00002.png")
    train = load_insta(root, "train")
    want = np.repeat(grey[..., None], 3, -1) / 255
    np.testing.assert_allclose(train.images[1], want, atol=1e-7)
    np.testing.assert_array_equal(train.alpha[1], 1.0)
    np.testing.assert_allclose(train.images[2], want, atol=1e-7)
    np.testing.assert_allclose(train.alpha[2], rgba[..., 3] / 255, atol=1e-7)
    assert not np.array_equal(train.images[2], train.images[3])  # the others are still colour


def test_outside_paths_allowed_when_asked(tmp_path, sources):
    """`--allow-outside-paths` / allow_outside=True read what the default refuses."""
    from nerf_edu.avatar.insta import load_insta
    from nerf_edu.data import load_transforms

    root = Path(shutil.copytree(sources["ngp"], tmp_path / "ngp"))
    (tmp_path / "0000.png").write_bytes((root / "images" / "0000.png").read_bytes())
    frame(root / "transforms.json", 0, "file_path", "../0000.png")
    assert load_transforms(root, allow_outside=True).test.files[0] == tmp_path / "0000.png"

    root = Path(shutil.copytree(sources["insta"], tmp_path / "insta"))
    shutil.copy(root / "meshes" / "00000.obj", tmp_path / "m.obj")
    frame(root / TRAIN_JSON, 0, "mesh_path", "../m.obj")
    want = load_insta(sources["insta"], "train", load_depth=False, load_seg=False)
    got = load_insta(root, "train", load_depth=False, load_seg=False, allow_outside=True)
    np.testing.assert_array_equal(got.vertices, want.vertices)
    # the avatar trainer passes the flag through (`nerf-edu train --data DIR --allow-outside-…`)
    from nerf_edu.avatar.config import AvatarConfig
    from nerf_edu.avatar.train import load_avatar_data
    from nerf_edu.data import DatasetError

    got = load_avatar_data(AvatarConfig(data=str(root), allow_outside_paths=True))
    np.testing.assert_array_equal(got.train.frames.frame(0).vertices, want.vertices[0])
    with pytest.raises(DatasetError, match="mesh_path.*outside"):
        load_avatar_data(AvatarConfig(data=str(root)))


def test_huge_step_count_is_valid():
    """A huge but whole number of steps is a valid (if long) run: the config accepts it."""
    from nerf_edu.avatar.train import AvatarConfig
    from nerf_edu.train import TrainConfig

    assert TrainConfig(steps=10**9).steps == 10**9
    assert AvatarConfig(steps=10**9).steps == 10**9


def test_table_is_systematic():
    """At least 40 cases, each form present, ids unique."""
    forms = {p.values[0].form.split()[0] for p in CASES}
    assert {"blender", "ngp", "insta", "cli"} <= forms
    assert len(CASES) >= 40 and len({p.id for p in CASES}) == len(CASES)
