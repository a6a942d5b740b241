r"""A trained run as something any camera can look at: the one object the viewer, the
camera-path videos and the mesh export share.

The trainer renders only the views its dataset holds. Looking around a scene needs the same
field seen from a camera nobody captured: a camera-to-world matrix :math:`(4 \times 4`, OpenGL
convention: the camera looks down :math:`-z`, :math:`+y` up) and a pinhole
:class:`~nerf_edu.render.Intrinsics`. :class:`RunScene` loads a run's newest checkpoint (a NeRF,
hash-grid or voxel run of :mod:`nerf_edu.train`) and renders such a camera with exactly the
deterministic renderer the evaluation uses (``ModelSpec.render_image``), so a view of a test
camera here is the test render, pixel for pixel. :class:`AvatarRunScene` does the same for an
avatar run (one of its test frames — that frame's tracked mesh and expression — seen from any
camera), and :func:`open_scene` picks the one a run folder holds. :class:`StepTurns` is how
``train --view`` shares the fields: the training's thread renders the viewer's views between
its steps.

>>> import tempfile, pathlib
>>> from nerf_edu.train import TrainConfig, train
>>> run = pathlib.Path(tempfile.mkdtemp()) / "run"
>>> cfg = TrainConfig(scene="sphere", model="nerf", scene_size=8, steps=2, batch_rays=64,
...                   n_coarse=4, n_fine=0, width=8, depth=1)
>>> _ = train(cfg, out=run)
>>> scene = RunScene.open(run, device="cpu")
>>> c2w, k = scene.default_camera()
>>> scene.render(c2w, k).shape
(8, 8, 3)
"""

from __future__ import annotations

import queue
import threading
from pathlib import Path

import numpy as np
import torch

from nerf_edu.render import Intrinsics, pixel_rays
from nerf_edu.run.device import resolve_device

__all__ = ["AvatarRunScene", "RunScene", "StepTurns", "TurnLock", "look_at_c2w", "open_scene"]


def look_at_c2w(position, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """(4, 4) float64 camera-to-world (OpenGL) of a camera at ``position`` looking at
    ``target`` with ``up`` (world) pointing up in the image."""
    position, target, up = (np.asarray(v, dtype=np.float64) for v in (position, target, up))
    back = position - target
    back /= np.linalg.norm(back)
    right = np.cross(up, back)
    if np.linalg.norm(right) < 1e-9:  # looking along up: any right angle will do
        right = np.cross(np.array([1.0, 0.0, 0.0]) if abs(back[0]) < 0.9
                         else np.array([0.0, 1.0, 0.0]), back)
    right /= np.linalg.norm(right)
    true_up = np.cross(back, right)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, true_up, back, position
    return c2w


class RunScene:
    """A NeRF / ngp / voxel run's field, renderable from any camera (see the module docstring).

    ``config``, ``fields`` and ``data`` are those of :func:`nerf_edu.train.trainer.load_run`;
    ``lock`` (optional) is held around every render, so that a training that shares the fields
    (``train --view``) never steps while a view is drawn.
    """

    kind = "nerf"

    def __init__(self, config, fields: dict, data, *, device: torch.device | str = "cpu",
                 lock: threading.Lock | None = None, run_dir: Path | None = None,
                 step: int = 0) -> None:
        self.config, self.fields, self.data = config, fields, data
        self.device = torch.device(device)
        self.lock = lock if lock is not None else threading.Lock()
        self.run_dir, self.step = run_dir, int(step)

    @classmethod
    def open(cls, run_dir: str | Path, device: str = "auto") -> RunScene:
        """The newest checkpoint of the run folder ``run_dir``."""
        from nerf_edu.train.trainer import load_run

        config, fields, data, state = load_run(run_dir, device)
        return cls(config, fields, data, device=resolve_device(device), run_dir=Path(run_dir),
                   step=int(state["step"]))

    def latest_step(self) -> int | None:
        """The step of the newest checkpoint in the run folder now (None: none, or no folder)."""
        from nerf_edu.run.checkpoint import latest_checkpoint

        if self.run_dir is None:
            return None
        path = latest_checkpoint(self.run_dir / "checkpoints")
        return None if path is None else int(path.stem.split("_")[-1])

    def reload(self) -> int:
        """Load the run folder's newest checkpoint into this scene (the data is kept); the
        fields are swapped under :attr:`lock`. Returns the step now shown."""
        from nerf_edu.train.trainer import load_run

        _, fields, _, state = load_run(self.run_dir, str(self.device), dataset=self.data)
        with self.lock:
            self.fields, self.step = fields, int(state["step"])
        return self.step

    # -- the scene's geometry -----------------------------------------------------------------

    @property
    def aabb(self) -> np.ndarray:
        """(2, 3) float64 scene box [min, max] (world units)."""
        return self.data.aabb.detach().cpu().numpy().astype(np.float64)

    def cameras(self, split: str = "train") -> tuple[np.ndarray, list[Intrinsics]]:
        """Camera-to-world (N, 4, 4) float64 and pinhole intrinsics of a split's views."""
        views = self.data.splits[split]
        return (views.c2w.detach().cpu().numpy().astype(np.float64),
                [c.intrinsics() for c in views.cameras])

    def default_camera(self, split: str = "test", index: int = 0
                       ) -> tuple[np.ndarray, Intrinsics]:
        """One held-out camera: where a viewer or a video starts."""
        c2w, ks = self.cameras(split if split in self.data.splits else "train")
        return c2w[index], ks[index]

    # -- rendering ------------------------------------------------------------------------------

    @torch.no_grad()
    def render(self, c2w, intrinsics: Intrinsics, *, frame: int | None = None) -> np.ndarray:
        """(H, W, 3) float32 RGB in [0, 1] of the pinhole camera ``intrinsics`` at ``c2w``, over
        the dataset's background, by the evaluation's deterministic renderer. ``frame`` is for
        avatar runs and must be None here."""
        from nerf_edu.train.models import model_spec

        if frame is not None:
            raise ValueError("frame: a NeRF run has no frames; pass frame=None")
        spec = model_spec(self.config.model)
        c2w = np.asarray(c2w, dtype=np.float64)

        def render() -> np.ndarray:  # every torch operation of it: see _exclusive
            origins, directions = pixel_rays(intrinsics, torch.as_tensor(c2w))
            out = spec.render_image(
                self.config, self.fields, origins.to(torch.float32).to(self.device),
                directions.to(torch.float32).to(self.device), self.data.aabb.to(self.device),
                background=self.data.background.to(self.device))
            return out["rgb"].clamp(0, 1).cpu().numpy().astype(np.float32)

        return self._exclusive(render)

    def _exclusive(self, fn):
        """``fn()`` under :attr:`lock`; with :class:`StepTurns` (a training in this process),
        in the training's own thread, between two of its steps."""
        run = getattr(self.lock, "run", None)
        if run is not None:
            def no_grad():  # grad mode is a thread's: the training's has it on
                with torch.no_grad():
                    return fn()
            return run(no_grad)
        with self.lock:
            return fn()


class TurnLock:
    """A lock granted in the order it was asked for (first come, first served).

    A training loop that releases a plain :class:`threading.Lock` after a step and takes it
    again for the next one usually wins it back before a waiting thread wakes up, so a viewer
    waiting for its turn could starve. With this lock a step taken after the viewer asked
    waits for the viewer's render, and the two alternate (``train --view``)."""

    def __init__(self) -> None:
        self._cond = threading.Condition(threading.Lock())
        self._next = self._serving = 0

    def acquire(self) -> bool:
        with self._cond:
            ticket, self._next = self._next, self._next + 1
            while self._serving != ticket:
                self._cond.wait()
        return True

    def release(self) -> None:
        with self._cond:
            self._serving += 1
            self._cond.notify_all()

    def locked(self) -> bool:
        with self._cond:
            return self._next != self._serving

    def __enter__(self) -> TurnLock:
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()


class _Call:
    """A render handed to the training's thread: run once, by whoever claims it first."""

    def __init__(self, fn) -> None:
        self.fn, self.done = fn, threading.Event()
        self.result = self.error = None
        self._claim = threading.Lock()

    def claim(self) -> bool:
        return self._claim.acquire(blocking=False)

    def __call__(self) -> None:
        try:
            self.result = self.fn()
        except BaseException as err:  # raised again in the thread that asked
            self.error = err
        finally:
            self.done.set()


class StepTurns:
    """``train --view``: the viewer's renders run in the training's thread, between its steps.

    Two threads that take turns under a lock still do not share a CPU well with torch's CPU
    operators (measured on 2 cores: 64² renders every 0.2 s by a viewer thread, under a
    lock, held the training to a fifth of its steps per second; the same renders done by the
    training's own thread left it two thirds; and the same steps run in a thread other than
    the main one at about half speed — each thread that calls torch gets its own pool of
    OpenMP workers, and two pools contend for the cores). So a render asked for by a
    viewer thread while a training runs is queued, and the training's thread runs it after its
    step (:attr:`step_lock`, the training's side, is held around each step and serves the
    queue when released); once the training has ended (:meth:`retire`), or when asked from the
    training's thread, a render runs at once. Used as a context manager (a checkpoint swapped
    in) it is a plain :class:`TurnLock`.

    The queued call must hold *every* torch operation of the render, down to its rays and the
    final clamp (:meth:`RunScene.render` does): a viewer thread that runs even one parallel
    operator gets an OpenMP team of its own, and once a process has more OpenMP threads than
    cores, libgomp stops spinning at its barriers and puts the waiting workers to sleep, so
    every parallel operator of the training then sleeps and wakes its workers (measured on 2
    cores: 6 000 such context switches a second in the training's threads, and two thirds of its
    steps per second with the camera at rest and nothing rendered, for as long as that viewer
    thread lived)."""

    def __init__(self) -> None:
        self._lock = TurnLock()
        self._calls: queue.SimpleQueue = queue.SimpleQueue()
        self._trainer: int | None = None
        self._active = False
        self.step_lock = _TrainerSide(self)

    def __enter__(self) -> StepTurns:
        self._lock.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self._lock.release()

    def run(self, fn):
        """``fn()``, in the training's thread while it trains; returns what it returns."""
        if not self._active or threading.get_ident() == self._trainer:
            with self._lock:
                return fn()
        call = _Call(fn)
        self._calls.put(call)
        while not call.done.wait(0.25):
            if not self._active and call.claim():  # the training ended meanwhile
                with self._lock:
                    call()
        if call.error is not None:
            raise call.error
        return call.result

    def serve(self) -> None:
        """Run the renders asked for meanwhile (in the calling thread: the training's)."""
        while True:
            try:
                call = self._calls.get_nowait()
            except queue.Empty:
                return
            if call.claim():
                with self._lock:
                    call()

    def retire(self) -> None:
        """The training has ended: renders run in the threads that ask for them again."""
        self._active = False
        self.serve()


class _TrainerSide:
    """:attr:`StepTurns.step_lock`: held around each training step."""

    def __init__(self, turns: StepTurns) -> None:
        self.turns = turns

    def __enter__(self) -> _TrainerSide:
        t = self.turns
        t._trainer, t._active = threading.get_ident(), True
        t._lock.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.turns._lock.release()
        self.turns.serve()


class AvatarRunScene(RunScene):
    """An avatar run (:mod:`nerf_edu.avatar`), renderable from any camera: the same interface
    as :class:`RunScene`, plus :attr:`frames`, the number of test frames; ``render(c2w, k,
    frame=j)`` shows test frame ``j`` — its tracked mesh pose and expression — from the
    camera ``c2w``, ``k`` (:func:`nerf_edu.avatar.train.render_frame` with a camera
    override), over white as the evaluation renders it. ``fields`` is ``{"field": field}``,
    ``data`` an :class:`~nerf_edu.avatar.train.AvatarData`."""

    kind = "avatar"

    @classmethod
    def open(cls, run_dir: str | Path, device: str = "auto") -> AvatarRunScene:
        """The newest checkpoint of the avatar run folder ``run_dir``."""
        from nerf_edu.avatar.runs import load_avatar_run

        config, field, data, state = load_avatar_run(run_dir, device)
        return cls(config, {"field": field}, data, device=resolve_device(device),
                   run_dir=Path(run_dir), step=int(state["step"]))

    def reload(self) -> int:
        """Load the run folder's newest checkpoint into this scene's field (the frames and
        their cached geometry are kept). Returns the step now shown."""
        from nerf_edu.avatar.config import RESUMABLE, AvatarConfig, AvatarError
        from nerf_edu.avatar.train import build_field
        from nerf_edu.run.runs import open_run, restore

        _, ckpt, state = open_run(self.run_dir, AvatarConfig, resumable=RESUMABLE,
                                  error=AvatarError, device=self.device)
        field = build_field(self.config, self.data)
        restore(state, ckpt, {"field": field})
        field = field.to(self.device).eval()
        with self.lock:
            self.fields, self.step = {"field": field}, int(state["step"])
        return self.step

    @property
    def frames(self) -> int:
        """Test frames (each with its own tracked mesh and expression)."""
        return len(self.data.test)

    def _store(self, split: str):
        return self.data.train if split == "train" else self.data.test

    @property
    def aabb(self) -> np.ndarray:
        """(2, 3) float64 world box around the first test frame's mesh band (the field's own
        box is in the canonical space)."""
        grid = self.data.test.geometry(0).grid
        return np.stack([grid.lo.cpu().numpy(), grid.hi.cpu().numpy()]).astype(np.float64)

    def cameras(self, split: str = "train") -> tuple[np.ndarray, list[Intrinsics]]:
        """Camera-to-world (N, 4, 4) float64 and intrinsics of a split's frames."""
        store = self._store(split)
        c2w = np.asarray(store.frames.c2w, dtype=np.float64)
        return c2w, [store.intrinsics] * len(c2w)

    def default_camera(self, split: str = "test", index: int = 0
                       ) -> tuple[np.ndarray, Intrinsics]:
        c2w, ks = self.cameras(split)
        return c2w[index], ks[index]

    @torch.no_grad()
    def render(self, c2w, intrinsics: Intrinsics, *, frame: int | None = None) -> np.ndarray:
        """(H, W, 3) float32 RGB in [0, 1]: test frame ``frame`` (None: 0) seen from the
        pinhole camera ``intrinsics`` at ``c2w``, over white."""
        from nerf_edu.avatar.train import render_frame

        j = 0 if frame is None else int(frame)
        if not 0 <= j < self.frames:
            raise ValueError(f"frame: {j} is not a test frame; use 0..{self.frames - 1}")
        camera = (np.asarray(c2w, dtype=np.float64), intrinsics)
        return self._exclusive(lambda: render_frame(
            self.fields["field"], self.data.test, j, camera=camera)[0].cpu().numpy()
            .astype(np.float32))


def open_scene(run_dir: str | Path, device: str = "auto") -> RunScene:
    """:class:`AvatarRunScene` or :class:`RunScene` of the run folder ``run_dir``, by its
    config."""
    from nerf_edu.avatar.runs import is_avatar_run

    cls = AvatarRunScene if is_avatar_run(run_dir) else RunScene
    return cls.open(run_dir, device)
