r"""The live viewer: a trained run (or one that is training) in the browser.

``nerf-edu view RUN`` serves a page (`viser <https://viser.studio>`_) whose camera orbits, pans
and zooms with the mouse; for each connected browser a render thread draws that camera with
:meth:`~nerf_edu.view.scene.RunScene.render` — the evaluation's deterministic renderer — and
sends the image as the page's background. ``nerf-edu train --view`` runs the same viewer inside
the training process, on the fields being trained.

**Cameras.** viser reports a browser's camera as a position and a rotation ``wxyz`` (a unit
quaternion, :math:`R` in :math:`p_\text{world} = R\,p_\text{camera} + t`) in OpenCV's
convention — the camera looks down :math:`+z` with :math:`+y` pointing *down* the image — its
vertical field of view :math:`\theta_y` and the canvas size :math:`W \times H` in device pixels.
The renderer takes OpenGL's (looks down :math:`-z`, :math:`+y` up), so the two differ by a
half turn about the camera's :math:`x` axis,

.. math::
    c2w = \begin{pmatrix} R\,\mathrm{diag}(1, -1, -1) & t \\ 0 & 1 \end{pmatrix}, \qquad
    f_x = f_y = \frac{H / 2}{\tan(\theta_y / 2)}, \quad c_x = W/2, \quad c_y = H/2

(:func:`c2w_from_viser`, :func:`intrinsics_from_fov`).

**Progressive rendering.** A CPU renders a few ten thousand rays in a tenth of a second, a
browser canvas holds a million pixels. While the camera moves, each frame is rendered at the
resolution whose rays fit ``moving_seconds`` (0.1 s) by a running estimate of the cost of a
render (:class:`RayClock`: seconds per call and per ray, updated by every render, so a busier
CPU gets a coarser image), on one torch thread, and sent as JPEG; the browser stretches it over
the canvas. A browser's very first frame is smaller still (``first_seconds``), and every page
starts from a small render of the starting camera that the server holds for all of them.
Once the camera has rested ``rest_seconds``, finer levels follow — each about six times the
pixels of the last (:func:`level_sizes`), up to the canvas's own — rendered in bands of rows
on all torch threads, shown as they fill in, the last sent as a lossless PNG. Before each band
the camera is read again, so a refinement in progress is dropped as soon as the camera moves.
Nothing is rendered while no camera moves and no level is pending. The training cameras and
the scene box are added to a page once its first image is on its way (a browser drawing
without a GPU would otherwise draw them first).

**Sharing the CPU with a training.** In ``train --view`` each render the viewer asks for (a
whole coarse frame, or one band of a finer level) is run by the training's own thread between
two of its steps (:class:`~nerf_edu.view.scene.StepTurns`), so the two take turns on one torch
thread pool and never spin two pools against each other. Once a camera's finest level has been
shown, the view of the changing fields is drawn again — at the finest level that fits
``refresh_seconds``, then finer — from a budget that grows by ``refresh_share`` seconds per
second (at most ``refresh_burst``): at rest, the viewer takes at most that share of the time
(5 %: its renders and the encoding of their images); while the camera moves, its renders take
at most ``moving_share`` of the time (half: about five coarse frames a second). Every torch
operation of a render runs in the training's thread, none in a viewer thread (see
:class:`~nerf_edu.view.scene.StepTurns`). ``nerf-edu bench viewer`` measures what the training
keeps of its steps per second with a headless browser beside it (record in
``nerf_edu/bench/records/viewer.json``: on 2 cores, all of it at rest within the rounds'
spread, a quarter while the camera moves — when the browser, too, draws every frame in
software).
``nerf-edu view`` of a run that another process is training (its folder is locked) loads each
new checkpoint as it appears while a browser looks, under the same budget, with one torch
thread at the lowest priority (:func:`share_cpu`).
"""

from __future__ import annotations

import collections
import contextlib
import io
import math
import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nerf_edu.render import Intrinsics
from nerf_edu.run.result import RunError
from nerf_edu.view.scene import look_at_c2w

__all__ = [
    "RayClock",
    "Viewer",
    "ViewerError",
    "c2w_from_viser",
    "intrinsics_from_fov",
    "is_being_trained",
    "level_sizes",
    "keep_serving",
    "share_cpu",
    "train_with_viewer",
    "view_run",
    "view_training",
    "viser_from_c2w",
]

class ViewerError(RunError):
    """The viewer cannot start; the message says what to install or change."""


# --------------------------------------------------------------------------------------------
# Cameras: viser (OpenCV convention) <-> the renderer (OpenGL convention)
# --------------------------------------------------------------------------------------------

#: OpenCV camera axes (x right, y down, z forward) to OpenGL's (x right, y up, z backward).
_FLIP_YZ = np.diag([1.0, -1.0, -1.0])


def _quat_to_matrix(wxyz) -> np.ndarray:
    w, x, y, z = np.asarray(wxyz, dtype=np.float64) / np.linalg.norm(wxyz)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _matrix_to_quat(r) -> np.ndarray:
    """Unit quaternion (w, x, y, z), w >= 0, of the rotation matrix ``r`` (Shepperd)."""
    r = np.asarray(r, dtype=np.float64)
    t = np.trace(r)
    if t > 0:
        s = 2 * math.sqrt(1 + t)
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2 * math.sqrt(1 + r[0, 0] - r[1, 1] - r[2, 2])
        q = [(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
    elif r[1, 1] > r[2, 2]:
        s = 2 * math.sqrt(1 + r[1, 1] - r[0, 0] - r[2, 2])
        q = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s]
    else:
        s = 2 * math.sqrt(1 + r[2, 2] - r[0, 0] - r[1, 1])
        q = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def c2w_from_viser(position, wxyz) -> np.ndarray:
    """(4, 4) float64 OpenGL camera-to-world of a viser camera (OpenCV axes) at ``position``
    with rotation ``wxyz``.

    >>> c2w = c2w_from_viser([0, 0, 3], [0, 1, 0, 0])  # OpenCV camera turned to look down -z
    >>> c2w[:3, 2].round(6).tolist(), c2w[:3, 1].round(6).tolist()  # backward +z, up +y
    ([0.0, 0.0, 1.0], [0.0, 1.0, 0.0])
    """
    c2w = np.eye(4)
    c2w[:3, :3] = _quat_to_matrix(wxyz) @ _FLIP_YZ
    c2w[:3, 3] = np.asarray(position, dtype=np.float64)
    return c2w


def viser_from_c2w(c2w) -> tuple[np.ndarray, np.ndarray]:
    """``(position, wxyz)`` of the OpenGL camera-to-world ``c2w`` as viser writes a camera
    (OpenCV axes); the inverse of :func:`c2w_from_viser`."""
    c2w = np.asarray(c2w, dtype=np.float64)
    return c2w[:3, 3].copy(), _matrix_to_quat(c2w[:3, :3] @ _FLIP_YZ)


def intrinsics_from_fov(fov_y: float, width: int, height: int) -> Intrinsics:
    """Pinhole intrinsics of a ``width`` × ``height`` canvas with vertical field of view
    ``fov_y`` (radians): square pixels, principal point at the centre (as three.js draws)."""
    f = 0.5 * height / math.tan(0.5 * fov_y)
    return Intrinsics(fx=f, fy=f, cx=0.5 * width, cy=0.5 * height, w=int(width), h=int(height))


def fov_of(k: Intrinsics) -> float:
    """Vertical field of view (radians) of the intrinsics ``k``."""
    return 2 * math.atan(0.5 * k.h / k.fy)


def resized(k: Intrinsics, w: int, h: int) -> Intrinsics:
    """``k`` seen through a ``w`` × ``h`` grid of pixels over the same image plane (a coarse
    level: each pixel covers several of ``k``'s)."""
    sx, sy = w / k.w, h / k.h
    return Intrinsics(fx=k.fx * sx, fy=k.fy * sy, cx=k.cx * sx, cy=k.cy * sy, w=int(w), h=int(h))


def rows_of(k: Intrinsics, r0: int, r1: int) -> Intrinsics:
    """The rows ``r0 .. r1-1`` of ``k``'s image as an image of their own (the same rays)."""
    return Intrinsics(fx=k.fx, fy=k.fy, cx=k.cx, cy=k.cy - r0, w=k.w, h=int(r1 - r0))


def level_sizes(width: int, height: int, coarse_rays: float, ratio: float = 6.0,
                min_side: int = 8) -> list[tuple[int, int]]:
    """The resolutions of the progressive levels of a ``width`` × ``height`` canvas: the
    coarse one holds about ``coarse_rays`` pixels (its short side at least ``min_side``, at
    most the canvas), each next about ``ratio`` times as many, the last the canvas itself (a
    level within a factor 2 of it is left out).

    >>> level_sizes(640, 480, 3000)
    [(63, 47), (154, 116), (379, 284), (640, 480)]
    """
    full = width * height
    scale = min(1.0, math.sqrt(max(coarse_rays, 1.0) / full))
    scale = min(1.0, max(scale, min_side / min(width, height)))
    sizes = []
    while scale * scale * full * 2 <= full:
        sizes.append((max(1, int(width * scale)), max(1, int(height * scale))))
        scale *= math.sqrt(ratio)
    sizes.append((int(width), int(height)))
    return sizes


def to_uint8(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) float in [0, 1] to uint8 as ``nerf-edu render`` writes its PNGs."""
    return (np.clip(image, 0, 1) * 255 + 0.5).astype(np.uint8)


class RayClock:
    """A running estimate of what a render costs: ``overhead`` seconds per call plus
    ``seconds_per_ray`` per ray (a geometric mean of the recent renders, weighted toward the
    latest), and the rays that fit a time.

    >>> clock = RayClock(seconds_per_ray=1e-5, overhead=0.002)
    >>> clock.rays(0.1)
    9800
    """

    def __init__(self, seconds_per_ray: float = 2e-5, overhead: float = 0.0,
                 weight: float = 0.5) -> None:
        self.seconds_per_ray, self.overhead = float(seconds_per_ray), float(overhead)
        self.weight = float(weight)

    @classmethod
    def fit(cls, small: tuple[int, float], large: tuple[int, float],
            max_overhead: float = 0.01) -> RayClock:
        """From two renders ``(rays, seconds)``, a tiny one (mostly the cost of a call, taken
        as the overhead, at most ``max_overhead``) and a larger one."""
        (_, t1), (n2, t2) = small, large
        overhead = max(0.0, min(t1, max_overhead, 0.5 * t2))
        return cls(max(t2 - overhead, 0.5 * t2, 1e-9) / max(n2, 1), overhead)

    def update(self, seconds: float, rays: int) -> None:
        if rays <= 0 or seconds <= 0:
            return
        observed = max(seconds - self.overhead, 0.25 * seconds) / rays
        self.seconds_per_ray = math.exp((1 - self.weight) * math.log(self.seconds_per_ray)
                                        + self.weight * math.log(observed))

    def rays(self, seconds: float) -> int:
        return max(1, int((seconds - self.overhead) / self.seconds_per_ray))

    def seconds(self, rays: int) -> float:
        return self.overhead + rays * self.seconds_per_ray


# --------------------------------------------------------------------------------------------
# Sharing the CPU with a training in another process
# --------------------------------------------------------------------------------------------


def is_being_trained(run_dir: str | Path) -> bool:
    """True when another process holds the run folder's training lock (``RUN/.lock``, see
    :func:`nerf_edu.run.runs.lock_run_dir`). Read from ``/proc/locks`` where there is one, so
    the lock is never taken (a training starting at that moment must not fail); elsewhere it
    is tried without blocking and let go at once."""
    path = Path(run_dir) / ".lock"
    try:
        inode = path.stat().st_ino
    except OSError:
        return False
    try:
        text = Path("/proc/locks").read_text()
    except OSError:
        text = None
    if text is not None:
        for line in text.splitlines():
            parts = line.split()
            if "FLOCK" in parts and any(p.count(":") == 2 and p.rsplit(":", 1)[1] == str(inode)
                                        for p in parts):
                return True
        return False
    try:  # pragma: no cover - no /proc
        import fcntl

        with open(path, "a+") as fh:
            try:
                fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                return True
            fcntl.flock(fh, fcntl.LOCK_UN)
    except (ImportError, OSError):
        pass
    return False


def share_cpu(niceness: int = 10) -> None:
    """Leave the CPU to a training in another process: one torch thread, and a lower priority
    for the calling thread and the threads it starts afterwards (Linux: priorities are a
    thread's) — ``os.nice``, and where there is one the idle scheduling class, whose threads
    run only on a core nothing else wants, so that they never hold up the training's threads
    (each of which waits for the others at every parallel step)."""
    import torch

    torch.set_num_threads(1)
    with contextlib.suppress(OSError, AttributeError):
        os.nice(niceness)
    with contextlib.suppress(OSError, AttributeError):
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))


# --------------------------------------------------------------------------------------------
# One browser: its render thread
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class View:
    """What one image shows: a camera (OpenGL ``c2w``, canvas intrinsics ``k``) and, for an
    avatar run, the test frame; ``key`` tells two views apart."""

    c2w: np.ndarray
    k: Intrinsics
    frame: int | None
    key: tuple


@dataclass
class Shown:
    """The image a browser shows: of which view, which scene version, which level."""

    key: tuple | None = None
    version: int = -1
    level: int = -1
    sizes: tuple = ()  #: the plan of levels, (w, h) each, coarse to the canvas
    image: np.ndarray | None = None  # float32 (h, w, 3)
    step: int = 0

    @property
    def levels(self) -> int:
        return len(self.sizes)


@dataclass
class Frame:
    """One image sent to a browser (the viewer's records, :attr:`Viewer.frames_sent`)."""

    time: float  #: time.perf_counter() when it was sent
    client: int  #: the browser (-1: every browser, the starting preview)
    kind: str  #: "move" (coarse: the camera moved), "refine", "refresh", "partial", "preview"
    level: int
    levels: int
    width: int
    height: int
    seconds: float  #: render seconds of the image (its level, for a partial one so far)
    format: str
    step: int


class ClientView:
    """The render loop of one connected browser (a thread), see the module docstring."""

    def __init__(self, viewer: Viewer, client) -> None:
        self.viewer, self.client = viewer, client
        self.shown = Shown()
        self.frame_index: int | None = 0 if viewer.frames else None
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._idle = False  # waiting with no timer: only a wake starts it again
        self._last_move = 0.0
        self._settled = False  # the finest level of this camera was shown once
        self._last_coarse: tuple[float, float] | None = None  # (end, seconds)
        self._bucket, self._bucket_time = 0.0, time.perf_counter()
        self._last_refresh = 0.0
        self._niced = viewer.shared_cpu
        self._first_sent: float | None = None
        self._last_readout = 0.0
        self._overlays: list | None = None  # this browser's frusta and box, once added
        self._overlay_lock = threading.Lock()
        self._gui()
        client.camera.on_update(lambda _camera: self.wake(moved=True))
        self.thread = threading.Thread(target=self._loop, name=f"nerf-edu view {client.client_id}",
                                       daemon=True)
        self.thread.start()

    # -- GUI -------------------------------------------------------------------------------

    def _gui(self) -> None:
        gui = self.client.gui
        viewer = self.viewer
        with gui.add_folder("Render"):
            self.gui_step = gui.add_text("Checkpoint step", str(viewer.scene.step), disabled=True)
            self.gui_level = gui.add_text("Level", "-", disabled=True)
            self.gui_ms = gui.add_text("ms / frame", "-", disabled=True)
            if viewer.frames:
                self.gui_frame = gui.add_slider("Test frame", min=0, max=max(viewer.frames - 1, 1),
                                                step=1, initial_value=0,
                                                disabled=viewer.frames < 2)

                @self.gui_frame.on_update
                def _(_event) -> None:
                    self.frame_index = int(self.gui_frame.value)
                    self.wake(moved=True)

    def _readouts(self, level: int, levels: int, size, seconds: float, step: int) -> None:
        with contextlib.suppress(Exception):  # a browser that just left
            self.gui_step.value = str(step)
            self.gui_level.value = f"{level + 1} of {levels} ({size[0]}x{size[1]})"
            self.gui_ms.value = f"{1000 * seconds:.0f}"

    # -- the training cameras and the scene box ---------------------------------------------

    def _add_overlays(self) -> None:
        """This browser's frusta and box: added once its first image is on its way, so that a
        browser drawing without a GPU shows the render first."""
        v, scene = self.viewer, self.client.scene
        visible, images = bool(v.gui_overlays.value), bool(v.gui_images.value)
        handles = []
        with contextlib.suppress(Exception):  # a browser that just left
            for spec in v.overlay_frusta:
                spec = dict(spec)
                i = spec.pop("index")
                image = v.thumbnail(i) if images else None
                handles.append((scene.add_camera_frustum(**spec, image=image, format="jpeg",
                                                         jpeg_quality=80, visible=visible), i))
            handles.append((scene.add_line_segments(
                "/scene_box", points=v.overlay_box, colors=(230, 120, 30), thickness=2.0,
                thickness_units="screen", visible=visible), None))
        with self._overlay_lock:
            self._overlays = handles
            self._overlay_state = (visible, images)
        self.show_overlays(bool(v.gui_overlays.value), bool(v.gui_images.value))

    def show_overlays(self, visible: bool, images: bool) -> None:
        with self._overlay_lock:
            if self._overlays is None:  # not added yet: they are added as the GUI says
                return
            was_visible, had_images = self._overlay_state
            self._overlay_state = (visible, images)
        with contextlib.suppress(Exception):
            for handle, i in self._overlays:
                if visible != was_visible:
                    handle.visible = visible
                if i is not None and images != had_images:
                    handle.image = self.viewer.thumbnail(i) if images else None

    # -- the loop --------------------------------------------------------------------------

    def wake(self, moved: bool = False) -> None:
        if moved:
            self._last_move = time.perf_counter()
        self._wake.set()

    def scene_changed(self) -> None:
        """The fields changed: wake the loop only if it sleeps without a timer (a loop that
        waits for its budget looks again when that runs out) — a training calls this after
        every step, and a thread woken that often would take the interpreter from it."""
        if self._idle:
            self._wake.set()

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()

    def read_view(self) -> View | None:
        """The browser's camera now (None before it reported a canvas)."""
        cam = self.client.camera
        try:
            for _ in range(3):  # the fields of one camera message, not of two
                stamp = cam.update_timestamp
                position, wxyz = np.array(cam.position), np.array(cam.wxyz)
                fov, w, h = float(cam.fov), int(cam.image_width), int(cam.image_height)
                if cam.update_timestamp == stamp:
                    break
        except AssertionError:  # no camera message yet
            return None
        if w <= 0 or h <= 0 or not 0 < fov < math.pi:
            return None
        key = (tuple(position.tolist()), tuple(wxyz.tolist()), fov, w, h, self.frame_index)
        return View(c2w_from_viser(position, wxyz), intrinsics_from_fov(fov, w, h),
                    self.frame_index, key)

    def _loop(self) -> None:
        timeout = None
        while not self._stop.is_set():
            self._idle = timeout is None
            if self._idle and self.viewer.live and self._settled and \
                    self.viewer.version != self.shown.version:
                self._wake.set()  # changed just before this loop went idle
            self._wake.wait(timeout)
            self._idle = False
            self._wake.clear()
            if self._stop.is_set():
                break
            if self.viewer.shared_cpu and not self._niced:  # a training started meanwhile
                share_cpu()
                self._niced = True
            try:
                timeout = self._work()
            except Exception as err:  # noqa: BLE001 - a viewer must outlive one bad render
                if self._stop.is_set():
                    break
                self.viewer.log(f"nerf-edu view: render failed ({type(err).__name__}: "
                                f"{str(err)[:200]}); waiting for the next camera change")
                self.shown.key = None
                timeout = None
                self._wake.clear()
                self._wake.wait()

    def _work(self) -> float | None:
        """Render until nothing is pending; the seconds until a refresh may start (None:
        nothing to wait for but a camera move or a new scene)."""
        viewer = self.viewer
        while not self._stop.is_set():
            view = self.read_view()
            if view is None:
                return None
            shown = self.shown
            if view.key != shown.key:
                wait = self._moving_wait()
                if wait > 0:
                    return wait
                self._render_coarse(view)
                continue
            due = None
            if self._overlays is None and self._first_sent is not None:
                due = self._first_sent + viewer.overlay_delay - time.perf_counter()
                if due <= 0:
                    self._add_overlays()
                    continue
            budgeted = viewer.live and self._settled
            if budgeted and viewer.version != shown.version:  # the fields changed: again
                wait = max(self._budget_wait(), self._last_refresh + viewer.min_refresh
                           - time.perf_counter())
                if wait > 0:
                    return wait if due is None else min(wait, due)
                self._last_refresh = time.perf_counter()
                self._render_level(view, self._refresh_level(view), "refresh", budgeted)
                continue
            if shown.level < shown.levels - 1:
                rest = viewer.rest_seconds - (time.perf_counter() - self._last_move)
                if budgeted:
                    rest = max(rest, self._budget_wait())
                if rest > 0:
                    return rest if due is None else min(rest, due)
                self._render_level(view, shown.level + 1, "refine", budgeted)
                continue
            if due is not None:
                return due
            return None
        return None

    def _moving_wait(self) -> float:
        """While the camera moves over a scene that is training (here or in another process),
        a coarse frame of T seconds is followed by T (1 - m) / m seconds for the training
        (m = ``moving_share``)."""
        v = self.viewer
        if not (v.training or v.shared_cpu) or v.moving_share >= 1 or self._last_coarse is None:
            return 0.0
        end, seconds = self._last_coarse
        return end + seconds * (1 - v.moving_share) / v.moving_share - time.perf_counter()

    # -- a live scene at rest: drawn again within ``refresh_share`` of the time -------------

    def _tokens(self) -> float:
        """Render seconds the resting view may spend now: they accrue at ``refresh_share``
        seconds per second, up to ``refresh_burst``."""
        v, now = self.viewer, time.perf_counter()
        self._bucket = min(v.refresh_burst,
                           self._bucket + v.refresh_share * (now - self._bucket_time))
        self._bucket_time = now
        return self._bucket

    def _spend(self, seconds: float) -> None:
        """Take ``seconds`` of a resting view's work from the budget."""
        self._tokens()
        self._bucket -= seconds

    def _budget_wait(self, need: float | None = None) -> float:
        """Seconds until the bucket holds ``need`` (default: one band's worth)."""
        v = self.viewer
        need = min(v.moving_seconds if need is None else need, v.refresh_burst)
        return max(0.0, (need - self._tokens()) / v.refresh_share)

    def _refresh_level(self, view: View) -> int:
        """The level a changed scene is drawn again at: the finest whose render fits
        ``refresh_seconds`` (the finer ones follow, within the budget)."""
        v, sizes = self.viewer, self.shown.sizes
        clock = v.clock(v.rest_threads)
        fits = [i for i, (w, h) in enumerate(sizes) if clock.seconds(w * h) <= v.refresh_seconds]
        return max(fits) if fits else 0

    # -- rendering -------------------------------------------------------------------------

    def _render(self, view: View, k: Intrinsics, threads: int) -> tuple[np.ndarray, float]:
        """``view`` through ``k`` on ``threads`` torch threads (a setting of the whole process:
        with a training in it, ``threads`` is always the process's own, and nothing changes)."""
        import torch

        if torch.get_num_threads() != threads:
            torch.set_num_threads(threads)
        t0 = time.perf_counter()
        image = self.viewer.scene.render(view.c2w, k, frame=view.frame)
        seconds = time.perf_counter() - t0
        self.viewer.clock(threads).update(seconds, k.w * k.h)
        return image, seconds

    def _levels(self, view: View) -> list[tuple[int, int]]:
        v = self.viewer
        first = self.shown.key is None
        budget = v.first_seconds if first else v.moving_seconds
        rays = v.clock(v.moving_threads).rays(budget)
        return level_sizes(view.k.w, view.k.h, rays, min_side=v.min_side)

    def _render_coarse(self, view: View) -> None:
        """The camera moved: the whole image at the coarse level (not interrupted)."""
        version, step = self.viewer.version, self.viewer.scene.step
        sizes = tuple(self._levels(view))
        w, h = sizes[0]
        image, seconds = self._render(view, resized(view.k, w, h), self.viewer.moving_threads)
        self._last_coarse = (time.perf_counter(), seconds)
        self.shown = Shown(view.key, version, 0, sizes, image, step)
        final = len(sizes) == 1
        self._settled = final
        self._bucket, self._bucket_time = 0.0, time.perf_counter()
        self._send(image, "move", 0, len(sizes), seconds, final, step)

    def _render_level(self, view: View, level: int, kind: str, budgeted: bool = False) -> None:
        """Level ``level`` of the resting view, a band of rows at a time (each band about
        ``moving_seconds`` of rays); dropped when the camera moves. Shown while it fills in
        (every ``partial_seconds``), over the previous image. ``budgeted``: each band waits
        for its share of the time (a live scene at rest)."""
        v = self.viewer
        version, step = v.version, v.scene.step
        sizes = self.shown.sizes
        w, h = sizes[level]
        k = resized(view.k, w, h)
        previous = self.shown.image
        out = (_upscale(previous, w, h) if previous is not None
               else np.ones((h, w, 3), np.float32))
        spent, r0, last_partial = 0.0, 0, time.perf_counter()
        while r0 < h:
            if self._stop.is_set():
                return
            now = self.read_view()
            if now is None or now.key != view.key:  # moved: drop this level
                return
            threads = v.rest_threads
            rows = max(1, min(h - r0, v.clock(threads).rays(v.moving_seconds) // w))
            if budgeted and r0 > 0:
                wait = self._budget_wait(v.clock(threads).seconds(rows * w))
                if wait > 0:
                    self._wake.wait(wait)
                    self._wake.clear()
                    continue  # the camera may have moved meanwhile
            band, seconds = self._render(view, rows_of(k, r0, r0 + rows), threads)
            if budgeted:
                self._spend(seconds)
            out[r0:r0 + rows] = band
            spent += seconds
            r0 += rows
            if r0 < h and not budgeted and time.perf_counter() - last_partial >= \
                    v.partial_seconds:  # (a budgeted redraw is sent once it is done)
                self._send(out, "partial", level, len(sizes), spent, False, step)
                last_partial = time.perf_counter()
        final = level == len(sizes) - 1
        self.shown = Shown(view.key, version, level, sizes, out, step)
        if final and not self._settled:  # from now on a live scene is drawn within budget
            self._settled = True
            self._bucket, self._bucket_time = 0.0, time.perf_counter()
        t0 = time.perf_counter()
        self._send(out, kind, level, len(sizes), spent, final, step)
        if budgeted:  # encoding the image (a PNG at the finest level) is part of its cost
            self._spend(time.perf_counter() - t0)

    def _send(self, image: np.ndarray, kind: str, level: int, levels: int, seconds: float,
              final: bool, step: int) -> None:
        v = self.viewer
        fmt = "png" if final else "jpeg"
        pixels = to_uint8(image)
        try:
            self.client.scene.set_background_image(
                pixels, format=fmt, jpeg_quality=None if final else v.jpeg_quality)
        except Exception:  # noqa: BLE001 - the browser left meanwhile
            self.stop()
            return
        now = time.perf_counter()
        if self._first_sent is None:
            self._first_sent = now
        v._record(Frame(now, self.client.client_id, kind, level, levels, pixels.shape[1],
                        pixels.shape[0], seconds, fmt, step), pixels)
        if kind != "partial" and (final or now - self._last_readout >= 0.25):
            self._last_readout = now  # a few times a second while the camera moves
            self._readouts(level, levels, (pixels.shape[1], pixels.shape[0]), seconds, step)


def _upscale(image: np.ndarray, w: int, h: int) -> np.ndarray:
    """Nearest-neighbour resize of an (h0, w0, 3) image to (h, w, 3) (a new array)."""
    h0, w0 = image.shape[:2]
    ys = np.minimum((np.arange(h) + 0.5) * h0 / h, h0 - 1).astype(np.int64)
    xs = np.minimum((np.arange(w) + 0.5) * w0 / w, w0 - 1).astype(np.int64)
    return image[ys][:, xs].astype(np.float32, copy=True)


# --------------------------------------------------------------------------------------------
# The viewer
# --------------------------------------------------------------------------------------------


class Viewer:
    """A viser server showing ``scene`` (a :class:`~nerf_edu.view.scene.RunScene` or
    :class:`~nerf_edu.view.scene.AvatarRunScene`) to every browser that opens :attr:`url`.

    ``live``: the scene's fields change (a training in this process calls :meth:`changed`
    after each step, or ``watch`` reloads new checkpoints); a resting view is then drawn again
    within ``refresh_share`` of the time. ``watch``: poll the run folder every
    ``poll_seconds`` for a newer checkpoint and load it. ``shared_cpu``: another process is
    training this run (see :func:`share_cpu`). ``moving_seconds``: the render time of a frame
    while the camera moves; ``first_seconds``: of the first frame a browser gets.
    """

    def __init__(self, scene, *, host: str = "127.0.0.1", port: int = 8080, live: bool = False,
                 watch: bool = False, shared_cpu: bool = False, moving_seconds: float = 0.1,
                 first_seconds: float = 0.02, rest_seconds: float = 0.25,
                 partial_seconds: float = 0.7, refresh_share: float = 0.05,
                 refresh_seconds: float = 0.5, refresh_burst: float = 1.0,
                 moving_share: float = 0.5,
                 min_refresh: float = 1.0, poll_seconds: float = 1.0, jpeg_quality: int = 85,
                 min_side: int = 8, overlay_delay: float = 0.5, log=print,
                 label: str | None = None) -> None:
        try:
            import viser
        except ImportError:  # pragma: no cover - viser is a dependency
            raise ViewerError("the viewer needs viser; install it with `pip install "
                              "viser==1.1.1`") from None
        self.scene, self.log = scene, log
        self.live, self.watch = bool(live or watch), bool(watch)
        self.training = bool(live)  # a training in this process changes the fields
        self.shared_cpu = bool(shared_cpu)
        self.moving_seconds, self.first_seconds = float(moving_seconds), float(first_seconds)
        self.rest_seconds, self.partial_seconds = float(rest_seconds), float(partial_seconds)
        self.refresh_share, self.min_refresh = float(refresh_share), float(min_refresh)
        self.refresh_seconds, self.refresh_burst = float(refresh_seconds), float(refresh_burst)
        self.moving_share = float(moving_share)
        self.poll_seconds, self.jpeg_quality = float(poll_seconds), int(jpeg_quality)
        self.min_side, self.overlay_delay = int(min_side), float(overlay_delay)
        self.frames = int(getattr(scene, "frames", 0) or 0)
        self.version = 0
        import torch

        #: torch threads of a render: while the camera moves (1: a frame of a few thousand rays
        #: gains little from more, and on a CPU shared with the browser a second thread that
        #: waits for a core stalls the first), and at rest (all, unless a training in another
        #: process shares the CPU). With a training in this process, never changed: torch's
        #: thread count is the process's, not the calling thread's (measured: one
        #: ``set_num_threads(1)`` in a viewer thread slows the training's steps in the main
        #: thread by a quarter for good), and the training's thread renders on all the cores.
        self.moving_threads = max(1, torch.get_num_threads()) if self.training else 1
        self.all_threads = max(1, torch.get_num_threads())
        self._clocks: dict[int, RayClock] = {}
        self.records: list[Frame] = []
        #: the last images sent, ``(Frame, uint8 (h, w, 3))``, newest last
        self.recent: collections.deque = collections.deque(maxlen=8)
        self._records_lock = threading.Lock()
        self._clients: dict[int, ClientView] = {}
        self._clients_lock = threading.Lock()
        self._closed = threading.Event()
        self._thumbnails: dict[int, np.ndarray | None] = {}
        self._warm_up()
        import logging
        import warnings

        logging.getLogger("websockets").setLevel(logging.CRITICAL)
        # an image on its way to a browser that has just closed its page is dropped, quietly
        warnings.filterwarnings("ignore", message=r"Queued a \w+ on a closed connection")
        with contextlib.redirect_stdout(io.StringIO()):  # viser's banner: we print the URL
            self.server = viser.ViserServer(host=host, port=port, verbose=False,
                                            label=label or _label(scene))
        self.host = host
        self.port = int(self.server.get_port())
        self._setup_scene()
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)
        self._watcher = None
        if self.watch:
            self._watcher = threading.Thread(target=self._watch, name="nerf-edu view watch",
                                             daemon=True)
            self._watcher.start()

    # -- public ----------------------------------------------------------------------------

    @property
    def url(self) -> str:
        """The page to open: the server, with the run's starting camera in the address (so
        a browser's very first camera is already that one, not viser's default)."""
        host = "localhost" if self.host in ("0.0.0.0", "127.0.0.1", "::", "") else self.host
        return f"http://{host}:{self.port}/?{self.camera_query}"

    def changed(self) -> None:
        """The scene's fields changed (a training step, a new checkpoint): resting views are
        drawn again (within ``refresh_share``)."""
        self.version += 1
        for c in self.clients():
            c.scene_changed()

    def clients(self) -> list[ClientView]:
        with self._clients_lock:
            return list(self._clients.values())

    @property
    def frames_sent(self) -> list[Frame]:
        with self._records_lock:
            return list(self.records)

    def set_overlays(self, visible: bool) -> None:
        """Show or hide the training cameras and the scene box (the GUI's checkbox)."""
        if self.gui_overlays.value != bool(visible):
            self.gui_overlays.value = bool(visible)  # its callback updates every browser
        else:
            self._show_overlays()

    def _show_overlays(self) -> None:
        for c in self.clients():
            c.show_overlays(bool(self.gui_overlays.value), bool(self.gui_images.value))

    def close(self) -> None:
        self._closed.set()
        for c in self.clients():
            c.stop()
        with contextlib.suppress(Exception):
            self.server.stop()

    def serve_forever(self) -> None:
        """Block until interrupted (Ctrl-C) or :meth:`close`."""
        try:
            while not self._closed.wait(1.0):
                pass
        finally:
            self.close()

    @property
    def rest_threads(self) -> int:
        return 1 if self.shared_cpu else self.all_threads

    def clock(self, threads: int) -> RayClock:
        """The :class:`RayClock` of renders on ``threads`` torch threads."""
        if threads not in self._clocks:
            known = next(iter(self._clocks.values()), None)
            self._clocks[threads] = RayClock(known.seconds_per_ray, known.overhead) if known \
                else RayClock()
        return self._clocks[threads]

    # -- internals -------------------------------------------------------------------------

    def _record(self, frame: Frame, pixels: np.ndarray) -> None:
        with self._records_lock:
            self.records.append(frame)
            self.recent.append((frame, pixels))
            if len(self.records) > 10_000:
                del self.records[:5_000]

    def _warm_up(self) -> None:
        """Renders of the default camera before any browser connects: first-call costs are
        paid now, and the clocks of one thread and of all start from the measured cost of a
        tiny and a larger image (the fastest of four of each)."""
        import torch

        c2w, k = self.scene.default_camera()
        frame = 0 if self.frames else None

        def seconds(side: int) -> tuple[int, float]:
            small = resized(k, side, max(1, round(side * k.h / k.w)))
            best = math.inf
            for _ in range(4):
                t0 = time.perf_counter()
                self.scene.render(c2w, small, frame=frame)
                best = min(best, time.perf_counter() - t0)
            return small.w * small.h, best

        saved = torch.get_num_threads()
        try:
            for threads in sorted({self.moving_threads, self.rest_threads}):
                torch.set_num_threads(threads)
                seconds(8)  # first calls: kernels, caches
                self._clocks[threads] = RayClock.fit(seconds(4), seconds(40))
        finally:
            torch.set_num_threads(saved)

    def _setup_scene(self) -> None:
        scene, server = self.scene, self.server
        server.gui.configure_theme(show_logo=False, show_share_button=False)
        # the scene holds only lines and thumbnails: no environment map (an HDRI the browser
        # would load and prefilter) and no shadows, so a page opens and draws faster
        server.scene.configure_environment_map(None)
        server.scene.configure_default_lights(enabled=True, cast_shadow=False)
        c2w_train, ks = scene.cameras("train")
        up = _mean_up(c2w_train)
        server.scene.set_up_direction(tuple(up.tolist()))
        aabb = scene.aabb
        focus = _focus(c2w_train, aabb)
        c2w, k = scene.default_camera()
        position = c2w[:3, 3]
        forward = -c2w[:3, 2]
        distance = max(float(np.dot(focus - position, forward)), 1e-3)
        radius = float(np.median(np.linalg.norm(c2w_train[:, :3, 3] - focus, axis=1)))
        start = {"Position": position, "LookAt": position + distance * forward, "Up": up,
                 "Fov": fov_of(k)}
        cam = server.initial_camera
        cam.position, cam.look_at, cam.up = start["Position"], start["LookAt"], start["Up"]
        cam.fov, cam.near, cam.far = start["Fov"], max(1e-3, 0.01 * radius), 100 * radius
        self.camera_query = "&".join(
            f"initialCamera{name}=" + ",".join(f"{x:.6g}" for x in np.atleast_1d(value))
            for name, value in start.items())
        self._preview(look_at_c2w(start["Position"], start["LookAt"], up), start["Fov"])
        self.overlay_frusta = _frusta(c2w_train, ks, scale=0.08 * radius)
        self.overlay_box = _box_segments(aabb)
        with server.gui.add_folder("Scene"):
            self.gui_overlays = server.gui.add_checkbox("Cameras and box", True)
            # thumbnails are off at first: a browser without a GPU decodes and uploads every
            # one of them before it draws anything else
            self.gui_images = server.gui.add_checkbox("Camera images", False)
        self.gui_overlays.on_update(lambda _event: self._show_overlays())
        self.gui_images.on_update(lambda _event: self._show_overlays())

    def _preview(self, c2w: np.ndarray, fov: float, width: int = 64, height: int = 48
                 ) -> None:
        """The starting camera, rendered small once, as the scene's own background: a page
        that opens draws it with the rest of the scene, before it has even reported its
        camera (its own renders replace it; a canvas of another shape sees it stretched for
        that moment)."""
        image = to_uint8(self.scene.render(c2w, intrinsics_from_fov(fov, width, height),
                                           frame=0 if self.frames else None))
        self.server.scene.set_background_image(image, format="jpeg",
                                               jpeg_quality=self.jpeg_quality)
        #: ``(Frame, uint8 image)`` of that preview
        self.preview = (Frame(time.perf_counter(), -1, "preview", 0, 1, width, height, 0.0,
                              "jpeg", self.scene.step), image)
        self._record(*self.preview)

    def thumbnail(self, i: int) -> np.ndarray | None:
        """Training image ``i`` as a frustum's thumbnail (cached)."""
        if i not in self._thumbnails:
            self._thumbnails[i] = _thumbnail(self.scene, i)
        return self._thumbnails[i]

    def _connect(self, client) -> None:
        if self._closed.is_set():
            return
        view = ClientView(self, client)
        with self._clients_lock:
            self._clients[client.client_id] = view
        view.wake(moved=True)

    def _disconnect(self, client) -> None:
        with self._clients_lock:
            view = self._clients.pop(client.client_id, None)
        if view is not None:
            view.stop()

    def _watch(self) -> None:
        """Poll the run folder: a newer checkpoint is loaded and shown — while a browser is
        connected, and no more often than keeps the loading within ``refresh_share`` of the
        time; a training that starts in another process makes this viewer share the CPU."""
        failed_step, next_load = None, 0.0
        while not self._closed.wait(self.poll_seconds):
            run_dir = self.scene.run_dir
            if run_dir is not None and not self.shared_cpu and is_being_trained(run_dir):
                self.shared_cpu = True
                self.log("nerf-edu view: the run is training in another process; viewer "
                         "lowered to 1 thread, low priority")
                for c in self.clients():
                    c.wake()
            if not self.clients() or time.perf_counter() < next_load:
                continue  # nobody looks, or the last load was recent
            latest = self.scene.latest_step()
            if latest is None or latest == self.scene.step or latest == failed_step:
                continue
            t0 = time.perf_counter()
            try:
                step = self.scene.reload()
            except Exception as err:  # noqa: BLE001 - e.g. a checkpoint removed while read
                failed_step = latest
                self.log(f"nerf-edu view: could not load step {latest} ({type(err).__name__}"
                         f": {str(err)[:160]}); trying the next checkpoint")
                continue
            failed_step = None
            seconds = time.perf_counter() - t0
            next_load = t0 + seconds / self.refresh_share
            self.log(f"nerf-edu view: showing step {step}")
            self.changed()


def _frusta(c2w: np.ndarray, ks: list[Intrinsics], scale: float, limit: int = 100
            ) -> list[dict]:
    """The training cameras as viser frusta (keyword arguments, ``index`` the image): one per
    distinct pose (an avatar's camera is often fixed), at most ``limit``, evenly spaced."""
    poses = []
    for i in range(len(c2w)):
        if not any(np.allclose(c2w[i], c2w[j], atol=1e-6) for j in poses[-4:]):
            poses.append(i)
    if len(poses) > limit:
        poses = [poses[int(round(x))] for x in np.linspace(0, len(poses) - 1, limit)]
    out = []
    for n, i in enumerate(poses):
        position, wxyz = viser_from_c2w(c2w[i])
        k = ks[i]
        out.append({"name": f"/cameras/{n:04d}", "fov": fov_of(k), "aspect": k.w / k.h,
                    "scale": scale, "thickness": 1.5, "thickness_units": "screen",
                    "wxyz": wxyz, "position": position, "color": (40, 90, 200), "index": i})
    return out


def _box_segments(aabb: np.ndarray) -> np.ndarray:
    """(12, 2, 3) float32: the edges of the box ``aabb``."""
    lo, hi = aabb
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                        for z in (lo[2], hi[2])])
    edges = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1]
    return np.stack([corners[[a, b]] for a, b in edges]).astype(np.float32)


def _label(scene) -> str:
    name = scene.run_dir.name if getattr(scene, "run_dir", None) is not None else "live"
    return f"nerf-edu {name} ({scene.config.model})"


def _mean_up(c2w: np.ndarray) -> np.ndarray:
    """The cameras' mean up direction (their +y; the nearest axis when within 10 degrees of
    one), or +z when they disagree."""
    up = np.asarray(c2w, dtype=np.float64)[:, :3, 1].mean(0)
    n = np.linalg.norm(up)
    if n < 0.3:
        return np.array([0.0, 0.0, 1.0])
    up /= n
    axis = np.zeros(3)
    axis[np.argmax(np.abs(up))] = np.sign(up[np.argmax(np.abs(up))])
    return axis if float(up @ axis) > math.cos(math.radians(10)) else up


def _focus(c2w: np.ndarray, aabb: np.ndarray) -> np.ndarray:
    """The point nearest to every camera's optical axis (least squares), kept inside the
    scene box; the box centre when the axes are (nearly) parallel."""
    c2w = np.asarray(c2w, dtype=np.float64)
    centre = 0.5 * (aabb[0] + aabb[1])
    a, b = np.zeros((3, 3)), np.zeros(3)
    for m in c2w:
        d = -m[:3, 2] / np.linalg.norm(m[:3, 2])
        p = np.eye(3) - np.outer(d, d)
        a += p
        b += p @ m[:3, 3]
    if len(c2w) < 2 or np.linalg.cond(a) > 1e6:
        return centre
    return np.clip(np.linalg.solve(a, b), aabb[0], aabb[1])


def _thumbnail(scene, i: int, side: int = 64) -> np.ndarray | None:
    """Training image ``i`` shrunk to at most ``side`` pixels (uint8), when it is in memory."""
    try:
        if getattr(scene, "kind", "nerf") == "avatar":
            image = scene.data.train.frames.frame(i).image
        else:
            image = scene.data.splits["train"].images[i].numpy()
    except Exception:  # noqa: BLE001 - a thumbnail is optional
        return None
    image = np.asarray(image)
    stride = max(1, int(math.ceil(max(image.shape[:2]) / side)))
    image = image[::stride, ::stride]
    return image if image.dtype == np.uint8 else to_uint8(image)


# --------------------------------------------------------------------------------------------
# `nerf-edu view RUN` and `nerf-edu train --view`
# --------------------------------------------------------------------------------------------


def _wait_for_checkpoint(run_dir: Path, log, poll: float = 1.0) -> None:
    """Block until a run that is training elsewhere writes its first checkpoint."""
    from nerf_edu.run.checkpoint import latest_checkpoint

    if latest_checkpoint(run_dir / "checkpoints") is not None:
        return
    log(f"nerf-edu view: {run_dir} is training in another process; waiting for its first "
        "checkpoint (Ctrl-C to stop)")
    while latest_checkpoint(run_dir / "checkpoints") is None:
        time.sleep(poll)


def view_run(run_dir: str | Path, *, host: str = "127.0.0.1", port: int = 8080,
             device: str = "auto", log=print, block: bool = True) -> Viewer:
    """`nerf-edu view RUN`: serve the newest checkpoint of ``run_dir`` and load each newer one
    as it appears. When another process is training the run, this process first takes one
    torch thread and a lower priority (:func:`share_cpu`). ``block``: serve until Ctrl-C
    (then return the closed viewer); else return the running one."""
    from nerf_edu.view.scene import open_scene

    run_dir = Path(run_dir)
    training = is_being_trained(run_dir)
    if training:  # before any thread starts: they inherit the priority
        share_cpu()
        if (run_dir / "config.json").is_file():
            _wait_for_checkpoint(run_dir, log)
    scene = open_scene(run_dir, device)
    viewer = Viewer(scene, host=host, port=port, watch=True, shared_cpu=training, log=log)
    what = "training in another process, " if training else ""
    message = (f"nerf-edu view: {run_dir} ({scene.config.model}, {what}step {scene.step}) at "
               f"{viewer.url}  (Ctrl-C to stop)")
    if not block:
        log(message)
        return viewer
    with contextlib.suppress(KeyboardInterrupt):
        log(message)
        viewer.serve_forever()
    viewer.close()
    return viewer


def view_training(run, *, host: str = "127.0.0.1", port: int = 8080, log=print) -> Viewer:
    """A viewer of the fields a :class:`~nerf_edu.run.loop.StepRun` (a NeRF / grid
    :class:`~nerf_edu.train.trainer.Training` or an
    :class:`~nerf_edu.avatar.train.AvatarTraining`) is training in this process: the run's
    thread does the viewer's renders between its steps (the scene's
    :class:`~nerf_edu.view.scene.StepTurns`), and each step marks the fields as changed."""
    from nerf_edu.view.scene import AvatarRunScene, RunScene, StepTurns

    lock = StepTurns()
    if hasattr(run, "field"):  # the avatar trainer
        scene = AvatarRunScene(run.config, {"field": run.field}, run.data, device=run.device,
                               lock=lock, run_dir=run.run_dir, step=run.step_count)
    else:
        scene = RunScene(run.config, run.fields, run.data, device=run.device, lock=lock,
                         run_dir=run.run_dir, step=run.step_count)
    viewer = Viewer(scene, host=host, port=port, live=True, log=log)

    def on_step(step) -> None:
        scene.step = step.step
        viewer.changed()

    run.step_lock, run.on_step, run.on_end = lock.step_lock, on_step, lock.retire
    log(f"nerf-edu view: the training at {viewer.url}")
    return viewer


def train_with_viewer(config, *, out=None, resume: bool = False, log=print,
                      host: str = "127.0.0.1", port: int = 8080, show_progress: bool = True):
    """`nerf-edu train --view` for the NeRF / grid trainer: :func:`~nerf_edu.train.train` with
    a :func:`view_training` viewer; returns ``(result, viewer)``, the viewer still serving."""
    from nerf_edu.train.trainer import Training

    run = Training(config, out=out, resume=resume, log=log)
    viewer = view_training(run, host=host, port=port, log=log)
    try:
        for _ in run.steps(show_progress):
            pass
    except BaseException:
        viewer.close()
        raise
    return run.result(), viewer


def keep_serving(viewer: Viewer, log=print) -> None:
    """After a ``train --view`` run: the viewer stays open on the trained fields until
    Ctrl-C."""
    with contextlib.suppress(KeyboardInterrupt):
        log(f"nerf-edu view: training done; the viewer stays open at {viewer.url} (Ctrl-C "
            "to stop)")
        viewer.serve_forever()
    viewer.close()
