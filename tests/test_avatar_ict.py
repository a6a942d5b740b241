"""The ICT face model's two forms (nerf_edu.avatar.ict.read_ict_model): the packed archive and
ICT-FaceKit's FaceXModel folder read to the same model; bad files are one-line errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from nerf_edu.avatar.ict import FACEX_REGIONS, face_albedo, read_ict_model
from nerf_edu.data.errors import DatasetError


@pytest.fixture(scope="module")
def full(shared_data):
    return read_ict_model(shared_data / "ict_face" / "ict_face_full.npz")


def polygons(model) -> list[list[int]]:
    """Polygons that split into ``model.triangles`` as the reader splits them, a quad
    (a, b, c, d) into (a, b, c), (a, c, d), with as many polygons per region as
    :data:`FACEX_REGIONS` says. Pairs that look like a split quad are merged; where a region
    then has too few polygons (a fan of triangles also looks like that), some merges are
    undone, which gives the same triangles back."""
    out = []
    for k, (_, count) in enumerate(FACEX_REGIONS):
        triangles = model.triangles[model.triangle_region == k].tolist()
        region, i = [], 0
        while i < len(triangles):
            a, b, c = triangles[i]
            if i + 1 < len(triangles) and triangles[i + 1][:2] == [a, c]:
                region.append([a, b, c, triangles[i + 1][2]])
                i += 2
            else:
                region.append([a, b, c])
                i += 1
        for j in range(len(region) - 1, -1, -1):
            if len(region) >= count:
                break
            if len(region[j]) == 4:
                a, b, c, d = region[j]
                region[j:j + 1] = [[a, b, c], [a, c, d]]
        assert len(region) == count, (FACEX_REGIONS[k], len(region))
        out += region
    return out


def write_obj_polygons(path, vertices_cm, faces=None):
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in vertices_cm]
    lines += ["f " + " ".join(f"{k + 1}/{k + 1}" for k in face) for face in faces or []]
    path.write_text("# written by a test\n" + "\n".join(lines) + "\n")


def facex_folder(tmp_path, model, n_identities=2, n_expressions=3):
    """A FaceXModel folder as ICT-FaceKit lays it out, written from ``model`` (centimetres,
    quads where the archive split them), with a few of its shapes."""
    folder = tmp_path / "FaceXModel"
    folder.mkdir()
    cm = model.vertices * 100
    write_obj_polygons(folder / "generic_neutral_mesh.obj", cm, polygons(model))
    for k in range(n_identities):
        write_obj_polygons(folder / f"identity{k:03d}.obj",
                           cm + model.identity_deltas[k].astype(np.float64) * 100)
    names = list(model.expression_names[:n_expressions])
    for k, name in enumerate(names):
        write_obj_polygons(folder / f"{name}.obj",
                           cm + model.expression_deltas[k].astype(np.float64) * 100)
    (folder / "vertex_indices.json").write_text(json.dumps(
        {"expressions": names, "idx_to_landmark_verts": model.landmarks68.tolist()}))
    return folder


def test_the_facex_folder_reads_as_the_archive(full, tmp_path):
    folder = facex_folder(tmp_path, full)
    model = read_ict_model(folder)
    np.testing.assert_allclose(model.vertices, full.vertices, atol=1e-8)
    assert np.array_equal(model.triangles, full.triangles)
    assert np.array_equal(model.triangle_region, full.triangle_region)
    assert model.region_names == full.region_names
    assert model.expression_names == full.expression_names[:3]
    np.testing.assert_allclose(model.expression_deltas, full.expression_deltas[:3], atol=1e-7)
    np.testing.assert_allclose(model.identity_deltas, full.identity_deltas[:2], atol=1e-7)
    assert np.array_equal(model.landmarks68, full.landmarks68)


def test_shapes_and_regions(full):
    beta = np.zeros(full.n_identities)
    beta[0] = 1.0
    e = np.zeros(full.n_expressions)
    e[full.expression_names.index("jawOpen")] = 1.0
    x = full.shape(beta, e)
    expected = full.vertices + full.identity_deltas[0] + \
        full.expression_deltas[full.expression_names.index("jawOpen")]
    np.testing.assert_allclose(x, expected, atol=1e-12)
    used, tri, ids = full.submesh(("face",))
    assert np.array_equal(used[tri], full.triangles[ids])  # the same triangles, renumbered
    assert set(full.triangle_region[ids].tolist()) == {full.region_names.index("face")}
    with pytest.raises(DatasetError, match="no region"):
        full.submesh(("nose",))


def test_face_albedo_lays_features_out_from_the_landmarks(full):
    colour = face_albedo(full)
    lips = np.unique(full.triangles[full.region_mask(("face",))])
    lm = full.vertices[full.landmarks68]
    cheek = 0.5 * (lm[3] + lm[48])
    near = lambda p: np.argmin(np.linalg.norm(full.vertices[lips] - p, axis=1))  # noqa: E731
    inside_lip = 0.5 * (lm[51] + lm[62])  # between the outer and inner upper lip
    red = colour[lips[near(inside_lip)]]
    skin = colour[lips[near(cheek)]]
    assert red[0] > red[1] + 0.2 and abs(skin[0] - red[0]) < 0.4  # lips red, cheek skin
    assert colour.shape == full.vertices.shape and np.all((colour >= 0) & (colour <= 1))


def test_bad_model_paths_are_one_line_errors(tmp_path):
    with pytest.raises(DatasetError, match="not found.*FaceXModel folder"):
        read_ict_model(tmp_path / "nothing.npz")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not an archive")
    with pytest.raises(DatasetError, match="not a numpy .npz archive"):
        read_ict_model(bad)
    np.savez(tmp_path / "partial.npz", vertices=np.zeros((3, 3)))
    with pytest.raises(DatasetError, match="triangles: missing"):
        read_ict_model(tmp_path / "partial.npz")
    folder = tmp_path / "FaceXModel"
    folder.mkdir()
    with pytest.raises(DatasetError, match="generic_neutral_mesh.obj: not found"):
        read_ict_model(folder)


def test_a_facex_folder_missing_a_shape_names_it(full, tmp_path):
    folder = facex_folder(tmp_path, full, n_identities=0, n_expressions=2)
    (folder / f"{full.expression_names[1]}.obj").unlink()
    with pytest.raises(DatasetError, match=f"{full.expression_names[1]}.obj: not found"):
        read_ict_model(folder)
