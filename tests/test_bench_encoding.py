"""Chapter 3's spectral-bias measurement (nerf_edu.bench.encoding.learning_times and its fits)."""

from __future__ import annotations

import inspect
import math

import numpy as np
import pytest
import torch

from nerf_edu.bench import encoding as bench


def test_component_amplitudes_read_back_each_sinusoid_exactly():
    sig = bench.sines_signal(512, (1, 3, 8, 16))
    x = sig.coords[sig.train, 0]
    amps = bench.component_amplitudes(sig.values[sig.train, 0] - 0.5, x, (1, 2, 3, 8, 16, 20))
    np.testing.assert_allclose(amps, [0.1, 0.0, 0.1, 0.1, 0.1, 0.0], atol=1e-12)
    # a single cosine of amplitude 0.3 at k = 5 (phase does not matter)
    amps = bench.component_amplitudes(0.3 * torch.cos(math.pi * 5 * x + 1.0), x, (4, 5, 6))
    np.testing.assert_allclose(amps, [0.0, 0.3, 0.0], atol=1e-12)


def test_sines_signal_range_and_bad_input():
    sig = bench.sines_signal(512)
    assert sig.values.shape == (512, 1) and int(sig.train.sum()) == 256
    assert 0.1 <= float(sig.values.min()) and float(sig.values.max()) <= 0.9
    for ks in ((), (0, 1), (2, 2), (128,)):  # 128 = half the 256 training points: Nyquist
        with pytest.raises(ValueError):
            bench.sines_signal(512, ks)


def test_growth_fits_tell_a_power_law_from_an_exponential():
    ks = [1, 2, 3, 4, 6, 8, 12, 16]
    power = bench.growth_fits(ks, [5 * k**2.5 for k in ks])
    assert power["power"]["exponent"] == pytest.approx(2.5)
    assert power["power"]["rms"] < 1e-12 < 0.1 < power["exponential"]["rms"]
    expo = bench.growth_fits(ks, [5 * math.exp(0.4 * k) for k in ks])
    assert expo["exponential"]["rate"] == pytest.approx(0.4)
    assert expo["exponential"]["rms"] < 1e-12 < 0.1 < expo["power"]["rms"]
    with pytest.raises(ValueError):
        bench.growth_fits([1, 2], [3, 4])
    with pytest.raises(ValueError):
        bench.growth_fits([1, 2, 3], [0, 4, 5])


def test_learning_times_uses_the_chapter_fit_network_and_optimiser():
    # the measurement is the spectral-bias experiment's own network: same defaults as fit()
    fit_defaults = inspect.signature(bench.fit).parameters
    lt_defaults = inspect.signature(bench.learning_times).parameters
    for name in ("width", "depth", "lr"):
        assert lt_defaults[name].default == fit_defaults[name].default, name


def test_learning_times_low_frequencies_first_and_stops_when_all_learned():
    res = bench.learning_times(True, ks=(1, 2, 4), max_steps=1500, width=64, n=256)
    assert res.relative.shape[1] == 3 and np.allclose(res.relative[0], 1.0)
    assert all(t is not None for t in res.steps), res.steps
    # the run stops at the step where the last frequency is learned
    assert res.relative.shape[0] == max(res.steps) + 1
    for j, t in enumerate(res.steps):
        assert res.relative[t, j] <= res.threshold < res.relative[:t, j].min()
    assert res.steps[0] < res.steps[1] < res.steps[2], res.steps  # spectral bias
    assert res.seconds > 0
    with pytest.raises(ValueError):
        bench.learning_times(True, ks=(1, 2), threshold=1.5)


def test_learning_times_reports_unlearned_frequencies_as_none():
    res = bench.learning_times(True, ks=(1, 16), max_steps=5, width=16, n=256)
    assert res.steps[1] is None and res.relative.shape[0] == 6
    assert res.reached()[0] == [k for k, t in zip(res.ks, res.steps, strict=True) if t]
