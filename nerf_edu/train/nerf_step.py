r"""NeRF's whole training step on one screen: the readable reference of what the trainer runs.

The trainer spreads one step of ``--model nerf`` over pieces it shares with the grid models:
:meth:`nerf_edu.train.Training.batch_step` draws the rays and forms the loss, the ``nerf``
spec's ``render_batch`` calls :func:`nerf_edu.train.render_rays` for the coarse and fine
passes, and :func:`nerf_edu.run.runs.take_step` steps the optimiser (refusing a non-finite
loss or gradient). :func:`nerf_training_step` writes the same algorithm out top to bottom from
the primitives — :func:`~nerf_edu.render.stratified_samples`, the field calls,
:func:`~nerf_edu.render.composite`, :func:`~nerf_edu.render.deltas_from_t`,
:func:`~nerf_edu.render.sample_pdf` — each line under the equation of Mildenhall et al. (2020)
it computes. It draws its random numbers from ``generator`` in the trainer's order (ray
indices, stratified jitter, inverse-CDF uniforms), so from the same generator state, fields
and optimiser both steps give the same loss and the same parameters
(``tests/test_train_nerf_step.py`` checks it bit for bit on the CPU).
"""

from __future__ import annotations

import torch

from nerf_edu.render import composite, deltas_from_t, sample_pdf, stratified_samples

__all__ = ["nerf_training_step"]


def nerf_training_step(coarse, fine, optimizer, origins, directions, colors, near, far,
                       *, n_rays: int, n_coarse: int, n_fine: int,
                       background: torch.Tensor | None = None,
                       generator: torch.Generator | None = None) -> float:
    r"""One step of NeRF on ``n_rays`` random training rays; returns its loss (eq. 6).

    coarse, fine: the two fields, ``field(x, d) -> (sigma, rgb)``; optimizer: over both.
    origins, directions, colors: (P, 3), every training pixel's ray and colour;
    near, far: (P,) the rays' :math:`[t_n, t_f]`; background: the colour behind the
    scene (None: black). Unlike the trainer's step, a non-finite loss is not refused.
    """
    # rays: a random batch of the training images' pixels, with their colours C(r)
    i = torch.randint(origins.shape[0], (n_rays,), generator=generator,
                      device=origins.device)
    o, d, c, t_n, t_f = origins[i], directions[i], colors[i], near[i], far[i]
    # eq. 2, stratified sampling: one uniform draw in each of N_c equal strata,
    # t_k ~ U[t_n + (k-1)/N_c (t_f - t_n), t_n + k/N_c (t_f - t_n)]
    t_c = stratified_samples(t_n, t_f, n_coarse, jitter=True, generator=generator)
    # coarse pass: the field at r(t) = o + t d, composited with eq. 3,
    # C_c = sum_i T_i (1 - exp(-sigma_i delta_i)) c_i = sum_i w_i c_i (eq. 5)
    x = o[:, None, :] + t_c[..., None] * d[:, None, :]
    sigma, rgb = coarse(x, d[:, None, :].expand_as(x))
    coarse_out = composite(sigma, rgb, deltas_from_t(t_c, t_f), background=background)
    # fine pass: w_i / sum_j w_j (eq. 5) is a piecewise-constant pdf on bins whose
    # edges are the midpoints between coarse samples (as in NeRF's code, the two end
    # samples are left out); N_f draws from it by inverse CDF, with no gradient
    mids = 0.5 * (t_c[..., 1:] + t_c[..., :-1])
    t_pdf = sample_pdf(mids, coarse_out.weights[..., 1:-1], n_fine, generator=generator)
    # the fine network composites all N_c + N_f samples, sorted (eq. 3 again)
    t_all = torch.sort(torch.cat([t_c, t_pdf], dim=-1), dim=-1).values
    x = o[:, None, :] + t_all[..., None] * d[:, None, :]
    sigma, rgb = fine(x, d[:, None, :].expand_as(x))
    fine_out = composite(sigma, rgb, deltas_from_t(t_all, t_f), background=background)
    # eq. 6: L = sum_r |C_c(r) - C(r)|^2 + |C_f(r) - C(r)|^2, here a mean over the
    # rays and colour channels (as in NeRF's code)
    loss = torch.mean((coarse_out.rgb - c) ** 2) + torch.mean((fine_out.rgb - c) ** 2)
    # the optimiser's step (Adam) on both networks' parameters
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    return loss.item()
