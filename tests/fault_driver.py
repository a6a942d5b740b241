"""Run ``nerf-edu ARGS`` and SIGKILL the process at a chosen point (used by test_faults.py).

    python tests/fault_driver.py POINT N -- train --out RUN ...

POINT is where the N-th occurrence kills the process, as a crash or ``kill -9`` would:

``step``        inside the N-th optimisation step, after the backward pass, before the update
``checkpoint``  half-way through writing the N-th checkpoint (half its bytes are on disk)
``eval``        inside the N-th held-out view's evaluation, after it was rendered
``render``      while the N-th PNG is written (a partial file on disk)

and ``memory N`` caps the process's address space at what it uses after start-up plus N MiB
(``RLIMIT_AS``, Linux), so that a large batch really runs out of memory.

Nothing here is library code: the hooks wrap the library's functions from outside.
"""

from __future__ import annotations

import io
import os
import signal
import sys
from pathlib import Path


def _die() -> None:
    sys.stdout.flush()
    sys.stderr.flush()
    os.kill(os.getpid(), signal.SIGKILL)


def _nth(n: int):
    count = {"calls": 0}

    def reached() -> bool:
        count["calls"] += 1
        return count["calls"] >= n

    return reached


def install(point: str, n: int) -> None:
    import torch

    reached = _nth(n)
    if point == "step":
        def before_update(optimizer, args, kwargs):
            if reached():
                _die()

        from torch.optim.optimizer import register_optimizer_step_pre_hook

        register_optimizer_step_pre_hook(before_update)
    elif point == "checkpoint":
        real_save = torch.save

        def half_save(obj, fh, *args, **kwargs):
            if not reached():
                return real_save(obj, fh, *args, **kwargs)
            buffer = io.BytesIO()
            real_save(obj, buffer, *args, **kwargs)
            data = buffer.getvalue()
            fh.write(data[: len(data) // 2])
            fh.flush()
            os.fsync(fh.fileno())
            _die()

        torch.save = half_save  # what nerf_edu.run.checkpoint calls
    elif point == "eval":
        import nerf_edu.avatar.train as avatar_train
        import nerf_edu.train.trainer as trainer

        for module in (trainer, avatar_train):
            real_psnr = module.psnr

            def psnr(a, b, _real=real_psnr):
                value = _real(a, b)
                if reached():
                    _die()
                return value

            module.psnr = psnr
    elif point == "render":
        from PIL import Image

        real_image_save = Image.Image.save

        def partial_save(self, fp, *args, **kwargs):
            if not reached():
                return real_image_save(self, fp, *args, **kwargs)
            buffer = io.BytesIO()
            real_image_save(self, buffer, format="PNG")
            with open(fp, "wb") as fh:
                fh.write(buffer.getvalue()[:100])
            _die()

        Image.Image.save = partial_save
    elif point == "memory":
        import resource

        import nerf_edu.cli  # noqa: F401  (start-up imports count as used, not as headroom)

        status = Path("/proc/self/status").read_text()
        used_kib = int(next(line for line in status.splitlines()
                            if line.startswith("VmSize:")).split()[1])
        limit = used_kib * 1024 + n * 2**20
        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    else:
        raise SystemExit(f"fault_driver: unknown point {point!r}")


if __name__ == "__main__":
    point, n, sep, *argv = sys.argv[1:]
    assert sep == "--", "usage: fault_driver.py POINT N -- ARGS"
    install(point, int(n))
    from nerf_edu.cli import main

    sys.exit(main(argv))
