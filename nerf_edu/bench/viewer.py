"""``nerf-edu bench viewer`` — what the live viewer costs a training beside it.

An ngp field is trained on the built-in ``shapes`` scene (the trainer's defaults) by a
:class:`~nerf_edu.train.trainer.Training` stepping in the main thread, as the command steps it,
with the viewer of ``nerf-edu train --view`` attached
(:func:`~nerf_edu.view.viewer.view_training`: the training holds the scene's lock around each
step, the viewer around each render). Its steps per second are counted over windows of equal
length, one after the other on the same run (once its rate is steady), in rounds of three
cases, each round beginning and ending without the viewer:

- ``no viewer``: no browser connected (the viewer is idle: nothing to render);
- ``at rest``: a headless Chromium (software WebGL) shows the viewer, the camera still — after
  the view has reached its finest level (``refine_seconds`` says how long that took with the
  training running); the viewer then only redraws the changing fields within its share;
- ``moving``: the mouse orbits the camera the whole window (coarse frames, 25 mouse moves a
  second).

``kind="window"`` records hold each window's steps per second (and the viewer's frames and
their median render time); ``kind="ratio"`` the mean of each case over the mean without the
viewer. Without ``--fast`` a fourth case runs ``nerf-edu train`` and ``nerf-edu view`` as two
processes (the viewer with one thread at a low priority), steps per second read from the
progress bar, with and without the page open at rest (``kind="process"``).

Chromium missing: only the training alone is measured, and a note says so.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from nerf_edu.instrument import Report

__all__ = ["CASES", "COLUMNS", "plot", "run", "sizes"]

COLUMNS = ["method", "kind", "case", "round", "seconds", "steps", "steps_per_second", "ratio",
           "frames", "coarse_ms", "refine_seconds"]

CASES = ("no viewer", "at rest", "moving")
CHROMIUM_ARGS = ["--no-sandbox", "--use-gl=swiftshader", "--enable-unsafe-swiftshader"]


def sizes(fast: bool) -> dict:
    """The only thing ``--fast`` changes: window length, rounds, the browser's canvas, the
    two-process case. Either way the training first takes ``warm_steps`` steps and until its
    rate is steady: an ngp step gets several times faster once the occupancy grid's warm-up
    (256 steps) is over and empty space is skipped."""
    if fast:
        return {"window": 8.0, "rounds": 1, "warm_steps": 320, "processes": False,
                "viewport": {"width": 480, "height": 360}}
    return {"window": 20.0, "rounds": 2, "warm_steps": 320, "processes": True,
            "viewport": {"width": 640, "height": 480}}


def _chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


class _Trainer:
    """The run, stepping in the main thread as ``nerf-edu train --view`` steps it (:meth:`loop`,
    until :meth:`stop`); the time each step ended. (In another thread the same steps run at
    about half the rate on this machine's torch build: the baseline would not be the
    command's.)"""

    def __init__(self, run) -> None:
        self.run, self.ends = run, []
        self.done = threading.Event()

    def loop(self) -> None:
        for _ in self.run.steps(False):
            self.ends.append(time.perf_counter())
            if self.done.is_set():
                return

    def stop(self) -> None:
        self.done.set()

    def steps_between(self, t0: float, t1: float) -> int:
        return sum(t0 < t <= t1 for t in self.ends)

    def warm_up(self, steps: int, window: float = 3.0, tolerance: float = 0.15,
                timeout: float = 600.0) -> None:
        """Until ``steps`` steps are done and two windows in a row agree on the rate."""
        t0 = time.perf_counter()
        while len(self.ends) < steps and time.perf_counter() - t0 < timeout:
            time.sleep(0.1)
        rates = []
        while time.perf_counter() - t0 < timeout:
            start, n0 = time.perf_counter(), len(self.ends)
            time.sleep(window)
            rates.append((len(self.ends) - n0) / (time.perf_counter() - start))
            if len(rates) >= 2 and abs(rates[-1] - rates[-2]) <= tolerance * rates[-2]:
                return


def _window(trainer: _Trainer, viewer, seconds: float, during=None) -> dict:
    sent0 = len(viewer.frames_sent)
    t0 = time.perf_counter()
    if during is None:
        time.sleep(seconds)
    else:
        during(t0 + seconds)
    t1 = time.perf_counter()
    steps = trainer.steps_between(t0, t1)
    frames = [f for f in viewer.frames_sent[sent0:] if f.kind != "partial"]
    coarse = [1000 * f.seconds for f in frames if f.kind == "move"]
    return {"seconds": t1 - t0, "steps": steps, "steps_per_second": steps / (t1 - t0),
            "frames": len(frames), "coarse_ms": float(np.median(coarse)) if coarse else None}


def _orbit(page, until: float) -> None:
    """Drag the camera along a figure of eight until ``until`` (perf_counter seconds), in the
    canvas's lower left, clear of the control panel."""
    box = page.locator("canvas").first.bounding_box()
    cx, cy = box["x"] + 0.3 * box["width"], box["y"] + 0.7 * box["height"]
    page.mouse.move(cx, cy)
    page.mouse.down()
    angle = 0.0
    while time.perf_counter() < until:
        angle += 0.15
        page.mouse.move(cx + 70 * np.sin(angle), cy + 30 * np.sin(2 * angle), steps=1)
        page.wait_for_timeout(40)
    page.mouse.up()


def _wait_finest(page, viewer, timeout: float) -> float | None:
    """Seconds until the browser's view shows its finest level (None: not within
    ``timeout``)."""
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < timeout:
        clients = viewer.clients()
        if clients:
            cv = clients[0]
            view, shown = cv.read_view(), cv.shown
            if view is not None and shown.key == view.key and shown.levels and \
                    shown.level == shown.levels - 1:
                return time.perf_counter() - t0
        page.wait_for_timeout(100)
    return None


def run(fast: bool = False) -> Report:
    from nerf_edu.train import TrainConfig
    from nerf_edu.train.trainer import Training
    from nerf_edu.view.viewer import view_training

    report = Report("viewer")
    size = sizes(fast)
    config = TrainConfig(scene="shapes", model="ngp", steps=10**9, eval_every=10**9,
                         checkpoint_every=10**9, device="cpu")
    training = Training(config)
    viewer = view_training(training, port=0, log=lambda *a: None)
    trainer = _Trainer(training)
    chromium = _chromium()
    failed: list[BaseException] = []

    def measure() -> None:  # in a thread, while the main thread trains
        try:
            trainer.warm_up(size["warm_steps"])
            if chromium is None:
                report.notes.append("chromium not found (apt-get install -y chromium): only "
                                    "the training without a viewer was measured")
                for r in range(size["rounds"]):
                    report.add({"method": config.method, "kind": "window",
                                "case": "no viewer", "round": r,
                                **_window(trainer, viewer, size["window"])})
            else:
                _in_process(report, config, trainer, viewer, chromium, size)
        except BaseException as err:  # handed to the main thread
            failed.append(err)
        finally:
            trainer.stop()

    control = threading.Thread(target=measure, name="bench viewer measurement", daemon=True)
    control.start()
    try:
        trainer.loop()
        control.join()
    finally:
        trainer.stop()
        viewer.close()
    if failed:
        raise failed[0]
    _ratios(report, config.method)
    if size["processes"] and chromium is not None:
        _two_processes(report, chromium, size)
    return report


def _in_process(report, config, trainer, viewer, chromium: str, size: dict) -> None:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium, args=CHROMIUM_ARGS)
        try:
            for r in range(size["rounds"]):
                rec = {"method": config.method, "kind": "window", "round": r}
                report.add({**rec, "case": "no viewer",
                            **_window(trainer, viewer, size["window"])})
                page = browser.new_page(viewport=size["viewport"], device_scale_factor=1)
                page.goto(viewer.url + "&fixedDpr=1")
                refine = _wait_finest(page, viewer, timeout=180.0)
                report.add({**rec, "case": "at rest", "refine_seconds": refine,
                            **_window(trainer, viewer, size["window"])})
                report.add({**rec, "case": "moving",
                            **_window(trainer, viewer, size["window"],
                                      during=lambda until, page=page: _orbit(page, until))})
                page.close()
                time.sleep(1.0)  # the viewer lets the closed page go
                # the training alone again: the baseline on both sides of the viewer's windows
                report.add({**rec, "case": "no viewer",
                            **_window(trainer, viewer, size["window"])})
        finally:
            browser.close()


def _ratios(report: Report, method: str) -> None:
    windows = report.where(kind="window")
    base = [r["steps_per_second"] for r in windows if r["case"] == "no viewer"]
    if not base:
        return
    mean = float(np.mean(base))
    for case in CASES:
        rates = [r["steps_per_second"] for r in windows if r["case"] == case]
        if rates:
            report.add({"method": method, "kind": "ratio", "case": case,
                        "steps_per_second": float(np.mean(rates)),
                        "ratio": float(np.mean(rates)) / mean})
            if case != "no viewer":
                report.notes.append(f"{case}: {np.mean(rates):.2f} steps/s, "
                                    f"{np.mean(rates) / mean:.2f} of {mean:.2f} without the "
                                    "viewer")


# --------------------------------------------------------------------------------------------
# Two processes: `nerf-edu train` and `nerf-edu view RUN`
# --------------------------------------------------------------------------------------------


class _Progress:
    """The steps of a `nerf-edu train` process, read from its progress bar as it goes
    (``(time, step)`` samples): its stderr is a pseudo-terminal, where the bar is shown."""

    def __init__(self, command: list[str]) -> None:
        import os
        import pty

        self.samples: list[tuple[float, int]] = []
        import fcntl
        import struct
        import termios

        master, slave = pty.openpty()
        # a terminal 200 columns wide: on one of no size the bar would be empty
        fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 50, 200, 0, 0))
        self.proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=slave)
        os.close(slave)
        self.thread = threading.Thread(target=self._read, args=(master,), daemon=True)
        self.thread.start()

    def _read(self, fd: int) -> None:
        import os
        import re

        buffer = ""
        while True:
            try:
                chunk = os.read(fd, 4096)
            except OSError:  # the process ended
                chunk = b""
            if not chunk:
                os.close(fd)
                return
            buffer += chunk.decode("utf-8", "replace")
            *parts, buffer = re.split(r"[\r\n]", buffer)
            for part in parts:
                m = re.search(r"(\d+)/\d+ \[", part)
                if m:
                    self.samples.append((time.perf_counter(), int(m.group(1))))

    def step(self) -> int:
        return self.samples[-1][1] if self.samples else 0

    def rate(self, seconds: float) -> dict:
        """Steps per second over the next ``seconds``."""
        t0, s0 = time.perf_counter(), self.step()
        time.sleep(seconds)
        t1, s1 = time.perf_counter(), self.step()
        return {"seconds": t1 - t0, "steps": s1 - s0, "steps_per_second": (s1 - s0) / (t1 - t0)}

    def warm_up(self, steps: int, window: float = 3.0, tolerance: float = 0.15,
                timeout: float = 600.0) -> None:
        t0 = time.perf_counter()
        while self.step() < steps and time.perf_counter() - t0 < timeout:
            time.sleep(0.2)
        rates = []
        while time.perf_counter() - t0 < timeout:
            rates.append(self.rate(window)["steps_per_second"])
            if len(rates) >= 2 and abs(rates[-1] - rates[-2]) <= tolerance * rates[-2]:
                return


def _two_processes(report: Report, chromium: str, size: dict) -> None:
    """`nerf-edu train` (checkpoints every 100 steps, its default) and, beside it, `nerf-edu
    view` of its run folder with the page open at rest."""
    from playwright.sync_api import sync_playwright

    window = size["window"]
    cli = [sys.executable, "-m", "nerf_edu.cli"]
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = Path(tmp) / "run"
        progress = _Progress([*cli, "train", "--scene", "shapes", "--model", "ngp", "--steps",
                              str(10**9), "--eval-every", str(10**9), "--out", str(run_dir)])
        train = progress.proc
        view = None
        try:
            progress.warm_up(size["warm_steps"])
            if train.poll() is not None:
                report.notes.append("two processes: the training ended early")
                return
            alone = progress.rate(window)
            view = subprocess.Popen([*cli, "view", str(run_dir), "--port", "0"],
                                    stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
            url = None
            while url is None:
                line = view.stdout.readline()
                if not line:
                    report.notes.append("two processes: `nerf-edu view` did not start")
                    return
                url = next((w for w in line.split() if w.startswith("http://")), None)
            with sync_playwright() as p:
                browser = p.chromium.launch(executable_path=chromium, args=CHROMIUM_ARGS)
                page = browser.new_page(viewport=size["viewport"], device_scale_factor=1)
                page.goto(url + "&fixedDpr=1")
                page.wait_for_timeout(1000 * min(30.0, 2 * window))  # refined, at rest
                beside = progress.rate(window)
                browser.close()
            after = progress.rate(window)
        finally:
            for proc in (view, train):
                if proc is not None:
                    proc.terminate()
                    try:
                        proc.wait(timeout=30)
                    except subprocess.TimeoutExpired:
                        proc.kill()
    base = 0.5 * (alone["steps_per_second"] + after["steps_per_second"])
    ratio = beside["steps_per_second"] / max(base, 1e-9)
    report.add({"method": "ngp", "kind": "process", "case": "no viewer", **alone})
    report.add({"method": "ngp", "kind": "process", "case": "at rest", **beside,
                "ratio": ratio})
    report.add({"method": "ngp", "kind": "process", "case": "no viewer", **after})
    report.notes.append(f"two processes (`nerf-edu view` of a run training in another): at "
                        f"rest {beside['steps_per_second']:.2f} steps/s, {ratio:.2f} of "
                        f"{base:.2f} without the viewer (before and after)")


def plot(report: Report, path: str | Path | None = None):
    """Steps per second of each window by case (bars: the mean), the ratio to the training
    alone written above each bar, and the 70 % mark."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    windows = report.where(kind="window")
    labels, means = [], []
    for i, case in enumerate(CASES):
        rates = [r["steps_per_second"] for r in windows if r["case"] == case]
        if not rates:
            continue
        labels.append(case)
        means.append(float(np.mean(rates)))
        ax.bar(i, means[-1], color="C0" if case == "no viewer" else "C1", alpha=0.7)
        ax.plot([i] * len(rates), rates, "k.", ms=6)
    process = report.where(kind="process")
    if process:
        i = len(labels)
        alone = [r["steps_per_second"] for r in process if r["case"] == "no viewer"]
        beside = [r for r in process if r["case"] == "at rest"]
        ax.bar(i - 0.2, float(np.mean(alone)), width=0.4, color="C0", alpha=0.7)
        ax.plot([i - 0.2] * len(alone), alone, "k.", ms=6)
        if beside:
            ax.bar(i + 0.2, beside[0]["steps_per_second"], width=0.4, color="C2", alpha=0.7)
            ax.annotate(f"{beside[0]['ratio']:.2f}", (i + 0.2, beside[0]["steps_per_second"]),
                        textcoords="offset points", xytext=(0, 4), ha="center", fontsize=9)
        labels.append("2 processes\n(alone | at rest)")
    if means:
        base = means[0]
        ax.axhline(0.7 * base, color="k", ls="--", lw=1, label="70 % of no viewer")
        for i, m in enumerate(means):
            ax.annotate(f"{m / base:.2f}", (i, m), textcoords="offset points", xytext=(0, 4),
                        ha="center", fontsize=9)
        ax.legend(fontsize=8, loc="lower left")
    ax.set_xticks(range(len(labels)), labels)
    ax.set_ylabel("training steps per second [1/s]")
    ax.set_title("ngp on shapes with the live viewer open (headless Chromium)")
    ax.grid(True, axis="y", alpha=0.3)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=110)
    return fig
