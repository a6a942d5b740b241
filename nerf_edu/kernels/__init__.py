r"""Fused CPU kernels: the hash encoding and the compositing of packed samples in one pass each.

The pure-torch code in :mod:`nerf_edu.fields.hashgrid` and :mod:`nerf_edu.render.composite` is
the definition the chapters teach: every equation a line. On the CPU it is slow for a reason
that has nothing to do with the maths — each line is a pass over a full-size tensor that is
written to fresh memory and read back (the hash encoding's corner indices alone are a
67 MB int64 tensor at 2^16 points × 16 levels × 8 corners). The kernels here compute the same
numbers with one loop over the points (or rays) that keeps everything in registers
(``csrc/kernels.cpp``, a torch C++ extension):

* ``nerf_edu::hash_encode`` — forward: for each level, for each point, the 8 corners' rows and
  trilinear weights and the weighted sum of the table's rows; backward: the table's gradient,
  each thread owning whole levels (levels own disjoint rows, so no atomic additions).
* ``nerf_edu::composite`` — forward and backward of NeRF's eq. 3 per ray (packed samples, or
  a dense batch as equal-length rays), front to back and back to front, in the log-space form
  of the reference (no cumulative product, no difference of running sums).

They are registered as torch custom operators (:func:`torch.library.custom_op`) with autograd,
so ``torch.autograd`` treats them as any other op. The extension is compiled on first use with
the machine's C++ compiler (about 40 s, once; torch caches it under ``TORCH_EXTENSIONS_DIR``,
default ``~/.cache/torch_extensions``; ``make setup`` builds it). Without a compiler, or with
``NERF_EDU_KERNELS=0``, :func:`available` is False and the callers use the reference (one
warning line says so, unless it was switched off on purpose). On CUDA the callers keep the
torch code (today's behaviour).

>>> import torch
>>> from nerf_edu.kernels import available
>>> isinstance(available(), bool)
True
"""

from __future__ import annotations

import os
import platform as _platform
import shutil
import sys
import threading
import warnings
from pathlib import Path

import torch
from torch import Tensor

__all__ = ["ENV", "available", "composite_fused", "extension", "hash_encode_fused", "reason",
           "usable"]

#: Set to 0 to use the pure-torch references everywhere.
ENV = "NERF_EDU_KERNELS"
_SOURCE = Path(__file__).with_name("csrc") / "kernels.cpp"
_state: dict = {"module": None, "tried": False, "reason": None}
_lock = threading.Lock()


def _disabled() -> bool:
    return os.environ.get(ENV, "1").strip().lower() in {"0", "false", "no", "off"}


def _cpu_flags() -> set[str]:
    try:
        with open("/proc/cpuinfo") as f:
            line = next((x for x in f if x.startswith("flags")), "")
    except OSError:
        return set()
    return set(line.split(":", 1)[-1].split())


def _attempts() -> list[tuple[str, list[str], list[str]]]:
    """The builds to try, best first: ``(name, compiler flags, linker flags)``. OpenMP
    (at::parallel_for over the threads torch uses) and, on x86-64 Linux, glibc's vector maths
    (libmvec: the compositing's exp / expm1 on 2–8 samples at once), with AVX2 where this CPU
    has it (a build of its own name, so that a cache shared with an older CPU never loads it);
    then without libmvec; then without OpenMP (one thread)."""
    # -ffp-contract=off: no fused multiply-adds the source does not write, so the hash
    # encoding's forward stays bitwise equal to the torch reference's
    base = ["-O3", "-ffp-contract=off"]
    attempts = [("nerf_edu_kernels_omp", base + ["-fopenmp"], ["-fopenmp"]),
                ("nerf_edu_kernels_serial", base, [])]
    if sys.platform.startswith("linux") and _platform.machine() in ("x86_64", "AMD64"):
        mvec = base + ["-fopenmp", "-fno-math-errno", "-DNERF_EDU_LIBMVEC"]
        attempts.insert(0, ("nerf_edu_kernels", mvec, ["-fopenmp", "-lmvec"]))
        if {"avx2", "fma"} <= _cpu_flags():
            attempts.insert(0, ("nerf_edu_kernels_avx2", mvec + ["-mavx2", "-mfma"],
                                ["-fopenmp", "-lmvec"]))
    return attempts


def _build():
    from torch.utils.cpp_extension import load

    try:  # torch runs `ninja` from PATH: the one pip installed beside this package comes first
        import ninja

        if ninja.BIN_DIR not in os.environ.get("PATH", "").split(os.pathsep):
            os.environ["PATH"] = ninja.BIN_DIR + os.pathsep + os.environ.get("PATH", "")
    except ImportError:
        pass
    errors = []
    for name, cflags, ldflags in _attempts():
        # a build that failed on this machine for this source and these flags is not tried
        # again in every new process (each try is a compiler run of ~40 s)
        marker = _failure_marker(name, cflags + ldflags)
        if marker is not None and marker.is_file():
            errors.append(marker.read_text()[:160])
            continue
        try:
            return load(name=name, sources=[str(_SOURCE)], extra_cflags=cflags,
                        extra_ldflags=ldflags, verbose=False)
        except Exception as err:  # noqa: BLE001 - a compiler's failure is reported, not raised
            errors.append(" ".join(str(err).split())[:160] or type(err).__name__)
            if marker is not None and shutil.which("c++") is not None:
                try:  # only where a compiler exists: its absence may be fixed by installing one
                    marker.parent.mkdir(parents=True, exist_ok=True)
                    marker.write_text(errors[-1])
                except OSError:
                    pass
    raise RuntimeError(errors[-1])


def _failure_marker(name: str, flags: list[str]) -> Path | None:
    """Where a failed build of ``name`` with ``flags`` of the current source is remembered."""
    import hashlib

    from torch.utils.cpp_extension import _get_build_directory

    try:
        root = Path(_get_build_directory(name, verbose=False))
    except Exception:  # noqa: BLE001
        return None
    key = hashlib.sha256(_SOURCE.read_bytes() + " ".join(flags).encode()).hexdigest()[:16]
    return root / f".failed-{key}"


def extension():
    """The compiled kernels (a Python module), built on first use; None where they cannot be
    (no C++ compiler or Python headers, an unusual platform, ``NERF_EDU_KERNELS=0``)."""
    with _lock:
        if not _state["tried"]:
            _state["tried"] = True
            if _disabled():
                _state["reason"] = f"switched off ({ENV}=0)"
            else:
                try:
                    if not _is_cached():
                        print("nerf-edu: building the fused CPU kernels (once, about 40 s)...",
                              file=sys.stderr, flush=True)
                    _state["module"] = _build()
                except Exception as err:  # noqa: BLE001
                    _state["reason"] = f"could not build them: {err}"
                    warnings.warn(f"fused CPU kernels unavailable ({_state['reason']}); using "
                                  "the pure-torch reference (slower)", stacklevel=3)
    return _state["module"]


def _is_cached() -> bool:
    from torch.utils.cpp_extension import _get_build_directory

    try:
        build = Path(_get_build_directory(_attempts()[0][0], verbose=False))
    except Exception:  # noqa: BLE001
        return False
    return any(build.glob("*.so")) or any(build.glob("*.pyd"))


def available() -> bool:
    """True when the fused kernels can run (building them now if needed)."""
    return extension() is not None


def reason() -> str | None:
    """Why the kernels are not used (None when they are, or were not tried yet)."""
    return _state["reason"]


def usable(*tensors: Tensor | None) -> bool:
    """True when the fused kernels apply to these tensors (None entries are ignored): all on
    the CPU, all float32 or all float64, and the kernels are available."""
    present = [t for t in tensors if t is not None]
    return (len({t.dtype for t in present}) == 1 and present[0].dtype in (torch.float32,
                                                                         torch.float64)
            and all(t.device.type == "cpu" for t in present) and available())


# --------------------------------------------------------------------------------------------
# The hash encoding
# --------------------------------------------------------------------------------------------


@torch.library.custom_op("nerf_edu::hash_encode", mutates_args=())
def _hash_encode(points: Tensor, table: Tensor, resolutions: Tensor, offsets: Tensor,
                 dense: Tensor, log2_hashmap_size: int) -> Tensor:
    return extension().hash_encode_forward(points.contiguous(), table.contiguous(), resolutions,
                                           offsets, dense, log2_hashmap_size)


@_hash_encode.register_fake
def _(points, table, resolutions, offsets, dense, log2_hashmap_size):
    return points.new_empty(points.shape[0], resolutions.shape[0] * table.shape[1])


def _hash_setup(ctx, inputs, output):
    points, table, resolutions, offsets, dense, log2 = inputs
    ctx.save_for_backward(points, resolutions, offsets, dense)
    ctx.log2, ctx.rows = log2, table.shape[0]


def _hash_backward(ctx, grad):
    points, resolutions, offsets, dense = ctx.saved_tensors
    grad_table = None
    if ctx.needs_input_grad[1]:
        grad_table = extension().hash_encode_backward(points.contiguous(), grad, resolutions,
                                                      offsets, dense, ctx.log2, ctx.rows)
    return None, grad_table, None, None, None, None


_hash_encode.register_autograd(_hash_backward, setup_context=_hash_setup)


def hash_encode_fused(points: Tensor, table: Tensor, resolutions: Tensor, offsets: Tensor,
                      dense: Tensor, log2_hashmap_size: int) -> Tensor:
    """The hash encoding of ``points`` (P, 3) in [0, 1] (clamped) with the flat ``table``
    (rows, F): (P, L·F), the same numbers as :class:`nerf_edu.fields.hashgrid.HashGrid`'s
    reference path. Differentiable in ``table`` (not in the points)."""
    if points.requires_grad:
        raise ValueError("hash_encode_fused: no gradient with respect to the points; use "
                         "HashGrid(implementation='scatter')")
    return _hash_encode(points.contiguous(), table, resolutions.contiguous(),
                        offsets.contiguous(), dense.contiguous(), int(log2_hashmap_size))


# --------------------------------------------------------------------------------------------
# Compositing
# --------------------------------------------------------------------------------------------


@torch.library.custom_op("nerf_edu::composite", mutates_args=())
def _composite(sigma: Tensor, color: Tensor, deltas: Tensor, t: Tensor, first: Tensor,
               background: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    rgb, opacity, depth, weights, trans, residual = extension().composite_forward(
        sigma.contiguous(), color.contiguous(), deltas.contiguous(), t.contiguous(),
        first.contiguous(), background.contiguous())
    return rgb, opacity, depth, weights, trans, residual


@_composite.register_fake
def _(sigma, color, deltas, t, first, background):
    r, c = first.shape[0] - 1, color.shape[1]
    return (sigma.new_empty(r, c), sigma.new_empty(r), sigma.new_empty(r),
            torch.empty_like(sigma), torch.empty_like(sigma), sigma.new_empty(r))


def _composite_setup(ctx, inputs, output):
    sigma, color, deltas, t, first, background = inputs
    _, _, _, weights, trans, residual = output
    # outputs the loss does not use arrive as None, not as zero tensors of the samples' size
    ctx.set_materialize_grads(False)
    ctx.save_for_backward(sigma, color, deltas, t, first, background, weights, trans,
                          residual)


def _composite_backward(ctx, g_rgb, g_opacity, g_depth, g_weights, g_trans, g_residual):
    # g_residual: T_N is an output for the backward pass only, never used downstream
    sigma, color, deltas, t, first, background, weights, trans, residual = ctx.saved_tensors
    r = first.shape[0] - 1

    def grad(g, shape):
        return torch.zeros(shape, dtype=sigma.dtype) if g is None else g.contiguous()

    def grad_or_empty(g):  # per-sample gradients: an empty tensor stands for zeros
        return sigma.new_zeros(0) if g is None else g.contiguous()

    need_deltas, need_t = ctx.needs_input_grad[2], ctx.needs_input_grad[3]
    d_sigma, d_color, d_deltas, d_t, d_bg = extension().composite_backward(
        grad(g_rgb, (r, color.shape[1])), grad(g_opacity, (r,)), grad(g_depth, (r,)),
        grad_or_empty(g_weights), grad_or_empty(g_trans), sigma, color, deltas, t,
        first, background, weights, trans, residual, need_deltas, need_t)
    return (d_sigma, d_color, d_deltas if need_deltas else None,
            d_t if need_t and t.numel() else None, None,
            d_bg if background.numel() else None)


_composite.register_autograd(_composite_backward, setup_context=_composite_setup)


def composite_fused(sigma: Tensor, color: Tensor, deltas: Tensor, t: Tensor | None,
                    first: Tensor, background: Tensor | None):
    """NeRF's eq. 3 on samples whose rays own the index ranges ``first[r] .. first[r + 1] - 1``
    (CSR offsets (R + 1,) int64; a dense (R, N) batch is ``arange(R + 1) * N``): ``sigma``,
    ``deltas`` and ``t`` (positions, for the depth; None: depth 0) (S,), ``color`` (S, C),
    ``background`` (C,), (R, C) or None. Returns ``(rgb (R, C), opacity (R,), depth (R,),
    weights (S,), transmittance (S,))``, the numbers of
    :func:`nerf_edu.render.composite.composite`, differentiable in every floating input."""
    # contiguous here, not inside the op: autograd saves the op's inputs as they were passed,
    # and the backward kernel reads them through raw pointers (an expanded background, stride
    # 0, would be read past its one element)
    empty = sigma.new_zeros(0)
    bg = empty if background is None else background.to(sigma.dtype)
    rgb, opacity, depth, weights, trans, _ = _composite(
        sigma.contiguous(), color.contiguous(), deltas.contiguous(),
        empty if t is None else t.contiguous(), first.to(torch.int64).contiguous(),
        bg.contiguous())
    return rgb, opacity, depth, weights, trans
