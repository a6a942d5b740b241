"""The fused CPU kernels (nerf_edu.kernels) against the pure-torch references they replace.

The other test files of the hash grid and of compositing run twice, on both paths
(``kernel_path`` in conftest.py); here the two are compared number for number, on extreme
inputs, against mpmath, and the fallback is checked (one warning, same numbers).
"""

from __future__ import annotations

import subprocess
import sys
import warnings

import mpmath
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from nerf_edu import kernels
from nerf_edu.fields.hashgrid import HashGrid
from nerf_edu.render.composite import composite
from nerf_edu.render.packed import composite_packed

pytestmark = pytest.mark.skipif(not kernels.available(),
                                reason=f"fused kernels unavailable: {kernels.reason()}")


def _grid(implementation, dtype=torch.float64, **kw):
    args = dict(n_levels=6, n_features_per_level=2, log2_hashmap_size=10, base_resolution=4,
                per_level_scale=1.6)
    args.update(kw)
    return HashGrid(**args, implementation=implementation, dtype=dtype,
                    generator=torch.Generator().manual_seed(0))


@given(st.integers(1, 8), st.sampled_from([1, 2, 4]), st.integers(6, 14), st.integers(0, 2**20))
def test_hash_fused_equals_scatter_forward_and_table_gradient(n_levels, n_features, log2, seed):
    gen = torch.Generator().manual_seed(seed)
    fused = _grid("fused", n_levels=n_levels, n_features_per_level=n_features,
                  log2_hashmap_size=log2)
    ref = _grid("scatter", n_levels=n_levels, n_features_per_level=n_features,
                log2_hashmap_size=log2)
    ref.load_state_dict(fused.state_dict())
    points = torch.rand(257, 3, dtype=torch.float64, generator=gen) * 1.2 - 0.1  # some outside
    points[:3] = torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [0.5, 1.0, 0.0]])
    upstream = torch.randn(257, n_levels * n_features, dtype=torch.float64, generator=gen)
    assert fused.uses_fused(points) and not ref.uses_fused(points)
    out_f, out_r = fused(points), ref(points)
    # the same corners, weights and summation order: equal to the last bit
    assert torch.equal(out_f, out_r)
    (out_f * upstream).sum().backward()
    (out_r * upstream).sum().backward()
    # the gradient sums the same terms in another order (level-major here, a scatter there)
    torch.testing.assert_close(fused.params.grad, ref.params.grad, rtol=1e-12, atol=1e-14)


def test_hash_fused_float32_and_batch_shape():
    fused, ref = _grid("fused", torch.float32), _grid("scatter", torch.float32)
    ref.load_state_dict(fused.state_dict())
    points = torch.rand(4, 5, 3, generator=torch.Generator().manual_seed(2))
    torch.testing.assert_close(fused(points), ref(points), rtol=0, atol=1e-6)
    assert fused(points).shape == (4, 5, fused.out_dim)


def test_hash_falls_back_where_the_kernel_does_not_apply():
    grid = _grid("auto")
    x = torch.rand(10, 3, dtype=torch.float64)
    assert grid.uses_fused(x)
    assert not grid.uses_fused(x.clone().requires_grad_())  # gradients for the points
    assert not _grid("auto", sparse_grad=True).uses_fused(x)  # sparse table gradients
    assert not _grid("scatter").uses_fused(x)
    with pytest.raises(ValueError, match="no gradient with respect to the points"):
        kernels.hash_encode_fused(x.requires_grad_(), grid.params, grid._res, grid._offsets,
                                  grid._dense, grid.log2_hashmap_size)


def _random_batch(seed, dtype, r=16, n=24, lo=-3.0, hi=2.0):
    gen = torch.Generator().manual_seed(seed)
    sigma = (10 ** torch.empty(r, n, dtype=torch.float64).uniform_(lo, hi, generator=gen))
    sigma[torch.rand(r, n, generator=gen) < 0.2] = 0.0
    deltas = torch.rand(r, n, dtype=torch.float64, generator=gen) * 0.2
    color = torch.rand(r, n, 3, dtype=torch.float64, generator=gen)
    return sigma.to(dtype), color.to(dtype), deltas.to(dtype), torch.cumsum(deltas, -1).to(dtype)


def _all_outputs(impl, sigma, color, deltas, t, background):
    s, c, d = (x.clone().requires_grad_() for x in (sigma, color, deltas))
    tt = t.clone().requires_grad_()
    bg = None if background is None else background.clone().requires_grad_()
    out = composite(s, c, d, background=bg, t=tt, implementation=impl)
    n = sigma.shape[-1]
    w = torch.linspace(0.5, 1.5, n, dtype=sigma.dtype)
    loss = (out.rgb.sum() + 2 * out.opacity.sum() + 0.3 * out.depth.sum()
            + (out.weights * w).sum() + (out.transmittance * w.flip(0)).sum())
    loss.backward()
    grads = [s.grad, c.grad, d.grad, tt.grad] + ([] if bg is None else [bg.grad])
    return list(out[:4]) + [out.depth] + grads


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-12), (torch.float32, 2e-5)])
@pytest.mark.parametrize("background", ["none", "shared", "per-ray"])
@pytest.mark.parametrize("seed", range(4))
def test_composite_fused_equals_reference_values_and_gradients(dtype, tol, background, seed):
    sigma, color, deltas, t = _random_batch(seed, dtype)
    bg = {"none": None, "shared": torch.tensor([0.2, 0.5, 0.9], dtype=dtype),
          "per-ray": torch.rand(sigma.shape[0], 3, dtype=dtype)}[background]
    ref = _all_outputs("reference", sigma, color, deltas, t, bg)
    fused = _all_outputs("fused", sigma, color, deltas, t, bg)
    for k, (a, b) in enumerate(zip(ref, fused, strict=True)):
        torch.testing.assert_close(b, a, rtol=tol, atol=tol, msg=f"output {k}")


def test_composite_fused_is_deterministic_and_reads_no_stale_memory():
    # an expanded (stride-0) background and non-contiguous inputs: the kernel must see copies
    sigma, color, deltas, t = _random_batch(7, torch.float64, r=64, n=40)
    bg = torch.tensor(0.3, dtype=torch.float64).expand(3)
    runs = [_all_outputs("fused", sigma.t().contiguous().t(), color, deltas, t, bg)
            for _ in range(3)]
    ref = _all_outputs("reference", sigma, color, deltas, t, bg)
    for k in range(len(ref)):
        assert torch.equal(runs[0][k], runs[1][k]) and torch.equal(runs[0][k], runs[2][k])
        torch.testing.assert_close(runs[0][k], ref[k], rtol=1e-12, atol=1e-12)


def _mp_dloss_dtau(taus, colors, background):
    """d/dτ_i of L = Σ rgb + opacity, exactly, by mpmath at 60 digits, with the scale of the
    terms it sums. With g_i = Σ_k c_ik, B = Σ_k bg_k and T_i = exp(-Σ_{k<i} τ_k):
    dL/dτ_i = T_i e^{-τ_i} g_i - Σ_{j>i} T_j (1 - e^{-τ_j}) g_j + T_N (1 - B)."""
    mpmath.mp.dps = 60
    n = len(taus)
    trans = [mpmath.exp(-mpmath.fsum(taus[:i])) for i in range(n + 1)]
    gsum = [mpmath.fsum(c) for c in colors]
    weight = [trans[j] * -mpmath.expm1(-taus[j]) * gsum[j] for j in range(n)]
    tail = trans[n] * (1 - mpmath.fsum(background))
    exact, scale = [], []
    for i in range(n):
        own = trans[i] * mpmath.exp(-taus[i]) * gsum[i]
        later = mpmath.fsum(weight[i + 1:])
        exact.append(own - later + tail)
        scale.append(abs(own) + later + abs(tail))
    return exact, scale


@pytest.mark.parametrize("seed", range(6))
def test_composite_fused_gradient_on_stiff_rays_against_mpmath(seed):
    """Densities over 24 decades and steps over 20: the fused backward pass (one back-to-front
    sum per ray) is within 1e-6 of the exact gradient in float64, or within 1e-13 of the size
    of the terms where the gradient is a cancellation of them."""
    gen = torch.Generator().manual_seed(seed)
    n = 10
    sigma = 10 ** torch.empty(1, n, dtype=torch.float64).uniform_(-12, 12, generator=gen)
    deltas = 10 ** torch.empty(1, n, dtype=torch.float64).uniform_(-10, 10, generator=gen)
    color = torch.rand(1, n, 3, dtype=torch.float64, generator=gen)
    bg = [0.3, 0.5, 0.7]
    taus = [mpmath.mpf(float(s)) * mpmath.mpf(float(d))
            for s, d in zip(sigma[0], deltas[0], strict=True)]
    cols = [[mpmath.mpf(float(x)) for x in c] for c in color[0]]
    exact, scale = _mp_dloss_dtau(taus, cols, bg)
    s = sigma.clone().requires_grad_()
    out = composite(s, color, deltas, background=torch.tensor(bg, dtype=torch.float64),
                    implementation="fused")
    (out.rgb.sum() + out.opacity.sum()).backward()
    assert bool(torch.isfinite(s.grad).all())
    for i in range(n):
        delta = mpmath.mpf(float(deltas[0, i]))
        want, got = exact[i] * delta, mpmath.mpf(float(s.grad[0, i]))
        # (values below float64's 1e-300 underflow to 0)
        assert abs(got - want) <= 1e-6 * abs(want) + 1e-13 * scale[i] * delta + 1e-300, \
            (i, float(got), float(want))


def test_composite_packed_fused_equals_reference():
    gen = torch.Generator().manual_seed(3)
    counts = torch.tensor([0, 5, 1, 0, 9, 3])
    rays = torch.repeat_interleave(torch.arange(6), counts)
    s = int(counts.sum())
    sigma = (torch.rand(s, dtype=torch.float64, generator=gen) * 20).requires_grad_()
    color = torch.rand(s, 3, dtype=torch.float64, generator=gen).requires_grad_()
    t0 = torch.rand(s, dtype=torch.float64, generator=gen).sort().values
    t1 = t0 + 0.05
    outs = {}
    for impl in ("reference", "auto"):
        out = composite_packed(sigma, color, t0, t1, rays, 6, 0.25, implementation=impl)
        grads = torch.autograd.grad(out.rgb.sum() + out.depth.sum(), (sigma, color))
        outs[impl] = (*out, *grads)
    for a, b in zip(outs["reference"], outs["auto"], strict=True):
        torch.testing.assert_close(b, a, rtol=1e-12, atol=1e-12)


def test_bad_csr_offsets_are_refused():
    x = torch.ones(4, dtype=torch.float64)
    c = torch.ones(4, 3, dtype=torch.float64)
    with pytest.raises(RuntimeError, match="first must rise from 0 to S"):
        kernels.composite_fused(x, c, x, None, torch.tensor([0, 3, 2, 4]), None)
    with pytest.raises(RuntimeError, match="first must rise from 0 to S"):
        kernels.composite_fused(x, c, x, None, torch.tensor([0, 3]), None)


def test_switched_off_falls_back_to_the_reference_with_the_same_numbers():
    code = ("import torch, warnings; warnings.simplefilter('error');"
            "from nerf_edu import kernels; from nerf_edu.render.composite import composite;"
            "s = torch.rand(3, 5, dtype=torch.float64); c = torch.rand(3, 5, 3, "
            "dtype=torch.float64);"
            "print(kernels.available(), kernels.reason());"
            "print(composite(s, c, s).rgb.sum().item() == "
            "composite(s, c, s, implementation='reference').rgb.sum().item())")
    out = subprocess.run([sys.executable, "-c", code], env={"NERF_EDU_KERNELS": "0",
                         "PATH": "/usr/bin:/bin"}, capture_output=True, text=True, check=True)
    assert out.stdout.split("\n")[:2] == ["False switched off (NERF_EDU_KERNELS=0)", "True"]


def test_a_failed_build_warns_once_and_the_reference_runs(monkeypatch):
    monkeypatch.setattr(kernels, "_state", {"module": None, "tried": False, "reason": None})

    def no_compiler():
        raise RuntimeError("no C++ compiler found")

    monkeypatch.setattr(kernels, "_build", no_compiler)
    monkeypatch.delenv(kernels.ENV, raising=False)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        s = torch.rand(2, 4, dtype=torch.float64)
        out = composite(s, torch.rand(2, 4, 3, dtype=torch.float64), s)
        composite(s, torch.rand(2, 4, 3, dtype=torch.float64), s)
        HashGrid(2, 2, 8, 4, per_level_scale=2.0)(torch.rand(5, 3))
    lines = [str(w.message) for w in caught]
    assert len(lines) == 1 and "no C++ compiler found" in lines[0] and "reference" in lines[0]
    assert bool(torch.isfinite(out.rgb).all()) and not kernels.available()


def test_a_build_that_failed_is_not_compiled_again(monkeypatch, tmp_path):
    """Each attempt that fails leaves a marker (per source and flags), so a new process goes
    straight to the build that works instead of re-running the compiler for each that does not."""
    import torch.utils.cpp_extension as ext

    monkeypatch.setattr(ext, "_get_build_directory", lambda name, verbose=False: str(tmp_path /
                                                                                       name))
    monkeypatch.setattr(kernels, "_attempts", lambda: [("a", ["-x"], []), ("b", ["-y"], [])])
    monkeypatch.setattr(kernels.shutil, "which", lambda program: f"/usr/bin/{program}")
    calls = []

    def load(name, **kw):
        calls.append(name)
        if name == "a":
            raise RuntimeError("unsupported flag -x")
        return f"module {name}"

    monkeypatch.setattr(ext, "load", load)
    assert kernels._build() == "module b" and calls == ["a", "b"]
    assert kernels._build() == "module b" and calls == ["a", "b", "b"]  # "a" not tried again
    assert "unsupported flag -x" in next((tmp_path / "a").glob(".failed-*")).read_text()
