"""The avatar field: shapes and dtypes, expression conditioning, the mouth region (the skip of
samples far from the mesh is tests/test_avatar_band.py)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from nerf_edu.avatar.field import AvatarField, mouth_region

SMALL_GRID = {"otype": "HashGrid", "n_levels": 4, "n_features_per_level": 2,
              "log2_hashmap_size": 10, "base_resolution": 4, "per_level_scale": 2.0}
BOX = [[-0.1, -0.1, -0.1], [0.1, 0.1, 0.1]]


def make_field(mode="mouth", **kw):
    torch.manual_seed(0)
    return AvatarField.from_config({"encoding": SMALL_GRID, "aabb": BOX, "expression": mode,
                                    "mouth_center": [0.0, -0.05, 0.05], "mouth_radius": 0.03,
                                    **kw})


def unit(n, seed=0):
    d = torch.randn(n, 3, generator=torch.Generator().manual_seed(seed))
    return d / d.norm(dim=-1, keepdim=True)


@pytest.mark.parametrize("mode", ["mouth", "everywhere", "none"])
def test_forward_shapes_and_dtypes(mode):
    field = make_field(mode)
    p = (torch.rand(7, 3) - 0.5) * 0.2
    out = field(p, unit(7), torch.rand(16))
    assert out.sigma.shape == (7,) and out.rgb.shape == (7, 3)
    assert out.sigma.dtype == out.rgb.dtype == torch.float32
    assert bool((out.sigma >= 0).all()) and bool(((out.rgb >= 0) & (out.rgb <= 1)).all())
    out64 = field.double()(p.double(), unit(7).double(), torch.rand(7, 16).double())
    assert out64.sigma.dtype == torch.float64
    # per-sample expressions give the same as one broadcast expression
    e = torch.rand(16)
    a = field.float()(p, unit(7), e)
    b = field(p, unit(7), e.expand(7, 16))
    torch.testing.assert_close(a.rgb, b.rgb)


def test_outside_the_box_has_zero_density():
    field = make_field("none")
    out = field(torch.tensor([[0.5, 0.0, 0.0], [0.0, 0.0, 0.0]]), unit(2), None)
    assert out.sigma[0].item() == 0.0 and out.sigma[1].item() > 0.0


def test_mouth_conditioning_only_inside_the_sphere():
    field = make_field("mouth")
    inside = torch.tensor([[0.0, -0.05, 0.05], [0.01, -0.04, 0.06]])
    outside = torch.tensor([[0.0, 0.05, 0.0], [0.05, 0.05, -0.05]])
    d = unit(2)
    e0, e1 = torch.zeros(16), torch.ones(16)
    out_far0, out_far1 = field(outside, d, e0), field(outside, d, e1)
    torch.testing.assert_close(out_far0.sigma, out_far1.sigma, rtol=0, atol=0)
    torch.testing.assert_close(out_far0.rgb, out_far1.rgb, rtol=0, atol=0)
    assert not torch.allclose(field(inside, d, e0).sigma, field(inside, d, e1).sigma)
    everywhere = make_field("everywhere")
    assert not torch.allclose(everywhere(outside, d, e0).sigma, everywhere(outside, d, e1).sigma)
    none = make_field("none")
    assert none.density_mlp.in_dim == none.encoding.out_dim


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match="expression"):
        make_field("lips")
    with pytest.raises(ValueError, match="aabb"):
        AvatarField.from_config({"encoding": SMALL_GRID, "expression": "none"})
    with pytest.raises(ValueError, match="unknown"):
        AvatarField.from_config({"colour": 1})
    with pytest.raises(ValueError, match="mouth_center"):
        AvatarField.from_config({"encoding": SMALL_GRID, "aabb": BOX, "expression": "mouth"})


def test_mouth_region_is_below_and_behind_the_nose_tip():
    v = np.array([[0.0, 0.0, 0.1], [0.05, 0.0, 0.0], [0.0, 0.1, 0.0]])
    np.testing.assert_allclose(mouth_region(v), [0.0, -0.025, 0.09])
