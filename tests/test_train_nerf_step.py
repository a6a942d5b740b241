"""nerf_training_step, NeRF's whole step written out (Chapter 4): it is the trainer's step, bit
for bit, from the same generator state, fields and optimiser; and, on its own, it samples
where NeRF's equations put the samples and lowers the loss."""

from __future__ import annotations

import pytest
import torch

from nerf_edu.data import load_transforms, write_scene
from nerf_edu.train import (
    TrainConfig,
    Training,
    build_fields,
    learning_rate,
    nerf_training_step,
    ray_bounds,
)

TINY = dict(width=16, depth=2, n_frequencies=2, sh_degree=1, n_coarse=8, n_fine=12,
            batch_rays=64, eval_views=1, device="cpu")


@pytest.fixture(autouse=True)
def one_thread():
    """Steps this small run fastest on one thread (and no slower when the machine is shared)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = write_scene("sphere", tmp_path_factory.mktemp("scene") / "sphere", size=16,
                       n_train=8, n_val=1, n_test=1)
    return load_transforms(root)


def _step(run: Training, step: int) -> float:
    """nerf_training_step on ``run``'s fields, optimiser, generator and rays, at the learning
    rate the trainer would set for ``step``."""
    c = run.config
    for group in run.optimizer.param_groups:
        group["lr"] = learning_rate(c, step)
    return nerf_training_step(run.fields["coarse"], run.fields["fine"], run.optimizer,
                              run.origins, run.directions, run.colors, run.near, run.far,
                              n_rays=c.batch_rays, n_coarse=c.n_coarse, n_fine=c.n_fine,
                              background=run.background, generator=run.generator)


def test_it_is_the_trainers_step_bit_for_bit(scene, kernel_path):
    """Two runs of one config start alike (the trainer seeds the fields' initialisation and
    the generator); one takes the trainer's steps (Training.step: learning rate, batch_step →
    render_rays → take_step), the other nerf_training_step. The random draws coincide (same
    generator, same order: ray indices, stratified jitter, inverse-CDF uniforms), so the
    losses, the parameters, Adam's moments and the generator's state are equal exactly."""
    cfg = TrainConfig(steps=20, eval_every=20, **TINY)
    trainer, reference = Training(cfg, dataset=scene), Training(cfg, dataset=scene)
    for step in range(1, 6):
        assert trainer.step().loss == _step(reference, step)
    for name in ("coarse", "fine"):
        a, b = trainer.fields[name].state_dict(), reference.fields[name].state_dict()
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a), name
    moments = [(trainer.optimizer.state[p], reference.optimizer.state[q]) for p, q in
               zip(trainer.optimizer.param_groups[0]["params"],
                   reference.optimizer.param_groups[0]["params"], strict=True)]
    assert all(torch.equal(s["exp_avg"], r["exp_avg"])
               and torch.equal(s["exp_avg_sq"], r["exp_avg_sq"]) for s, r in moments)
    assert torch.equal(trainer.generator.get_state(), reference.generator.get_state())


def test_a_different_draw_is_a_different_step(scene):
    """The equality above is not vacuous: another generator state gives another loss."""
    cfg = TrainConfig(steps=20, eval_every=20, **TINY)
    trainer, reference = Training(cfg, dataset=scene), Training(cfg, dataset=scene)
    reference.generator.manual_seed(cfg.seed + 1)
    assert trainer.step().loss != _step(reference, 1)


class Shell(torch.nn.Module):
    """A field that records where it is queried: opaque (σ = 50) on the sphere shell
    3.75 <= |x| <= 4.25, empty elsewhere, with a learnable constant colour."""

    def __init__(self) -> None:
        super().__init__()
        self.colour = torch.nn.Parameter(torch.full((3,), 0.5))
        self.queries: list[tuple[torch.Tensor, torch.Tensor]] = []

    def forward(self, x, d):
        self.queries.append((x.detach().clone(), d.detach().clone()))
        r = x.norm(dim=-1)
        sigma = torch.where((r >= 3.75) & (r <= 4.25), 50.0, 0.0)
        return sigma, self.colour.expand(*x.shape[:-1], 3)


def test_samples_lie_where_eqs_2_and_5_put_them():
    """Rays from the origin (so t = |x|), each with its own [t_n, t_f] read back from its
    direction: the coarse field gets one sample in each of the N_c equal strata (eq. 2); the
    fine field gets N_c + N_f sorted samples within [t_n, t_f], the coarse ones among them; and
    the N_f draws from the coarse weights (eq. 5) land at the shell, where the weights are —
    not spread like the strata, which put a quarter of them there."""
    gen = torch.Generator().manual_seed(0)
    n, n_coarse, n_fine = 256, 16, 32
    d = torch.nn.functional.normalize(torch.randn(n, 3, generator=gen), dim=-1)
    near, far = 2.0 + 0.5 * d[:, 2], 6.0 + 0.5 * d[:, 2]  # per-ray bounds, from the direction
    coarse, fine = Shell(), Shell()
    optimizer = torch.optim.Adam([*coarse.parameters(), *fine.parameters()], lr=1e-2)
    loss = nerf_training_step(coarse, fine, optimizer, torch.zeros(n, 3), d,
                              torch.rand(n, 3, generator=gen), near, far, n_rays=128,
                              n_coarse=n_coarse, n_fine=n_fine, background=torch.ones(3),
                              generator=gen)
    assert loss > 0
    (xc, dc), (xf, df) = coarse.queries[0], fine.queries[0]
    assert xc.shape == (128, n_coarse, 3) and xf.shape == (128, n_coarse + n_fine, 3)
    assert torch.equal(dc[:, 0], df[:, 0])  # the same rays, in the same order
    tc, tf = xc.norm(dim=-1), xf.norm(dim=-1)
    t_n, t_f = 2.0 + 0.5 * dc[:, 0, 2:3], 6.0 + 0.5 * dc[:, 0, 2:3]
    edges = t_n + (t_f - t_n) * torch.arange(n_coarse + 1) / n_coarse
    eps = 1e-5
    assert bool(((tc >= edges[:, :-1] - eps) & (tc <= edges[:, 1:] + eps)).all())  # eq. 2
    assert bool((tf.diff(dim=-1) >= -eps).all())
    assert bool(((tf >= t_n - eps) & (tf <= t_f + eps)).all())
    assert bool((tc[..., None] - tf[:, None, :]).abs().amin(dim=-1).lt(eps).all())
    window = (3.4, 4.4)
    inside = lambda t: ((t >= window[0]) & (t <= window[1])).sum()  # noqa: E731
    drawn = int(inside(tf) - inside(tc))  # fine samples in the window, less the coarse ones
    assert drawn >= 0.95 * 128 * n_fine, drawn / (128 * n_fine)
    assert inside(tc) <= 0.4 * tc.numel()  # the strata: a quarter of them there


def test_the_loss_falls(scene):
    """A few dozen steps on a tiny scene lower the loss (eq. 6) well below where it started."""
    cfg = TrainConfig(width=32, depth=2, n_frequencies=4, sh_degree=2, n_coarse=8, n_fine=16)
    torch.manual_seed(0)
    fields = build_fields(cfg, scene.aabb)
    optimizer = torch.optim.Adam([p for f in fields.values() for p in f.parameters()],
                                 lr=cfg.lr)
    origins, directions, colors = scene.train.all_rays()
    near, far = ray_bounds(origins, directions, scene.aabb, cfg.near_min)
    gen = torch.Generator().manual_seed(0)
    losses = [nerf_training_step(fields["coarse"], fields["fine"], optimizer, origins,
                                 directions, colors, near, far, n_rays=128, n_coarse=8,
                                 n_fine=16, background=scene.background, generator=gen)
              for _ in range(40)]
    first, last = sum(losses[:5]) / 5, sum(losses[-5:]) / 5
    assert last < 0.75 * first, (first, last)
