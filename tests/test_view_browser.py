"""The live viewer in a real browser: headless Chromium (playwright) on a `nerf-edu view` of a
tiny trained run. What the issue asks, measured and printed:

(i)   seconds from ``page.goto`` to the first rendered image on the page (screenshots polled;
      the image must be one the viewer rendered, not a blank canvas) — at most 2 s;
(ii)  images per second the browser receives while the mouse orbits the camera (coarse level)
      — at least 5;
(iii) the view at rest (finest level, lossless PNG) against ``RunScene.render`` of the camera
      the server sees, and against the run's own render of a test camera when the browser's
      camera is set to it — PSNR at least 35 dB.

Without Chromium the tests are skipped, except in CI (``CI`` set), where they fail and say how
to install it.
"""

from __future__ import annotations

import io
import math
import os
import shutil
import time

import numpy as np
import pytest

from nerf_edu.run.metrics import mse_to_psnr


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    return mse_to_psnr(float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)))


CHROMIUM_ARGS = ["--no-sandbox", "--use-gl=swiftshader", "--enable-unsafe-swiftshader"]
VIEWPORT = {"width": 480, "height": 360}
#: Everything but the WebGL canvas hidden (the control panel, notifications), layout unchanged.
HIDE_DOM = """
document.addEventListener('DOMContentLoaded', () => {
  const s = document.createElement('style');
  s.textContent = '* { visibility: hidden !important } canvas { visibility: visible !important }';
  document.head.appendChild(s);
});
"""


def _missing(what: str, fix: str):
    message = f"{what} is not available; {fix}"
    if os.environ.get("CI"):
        pytest.fail(f"{message} (CI is set: the viewer's browser test must run)")
    pytest.skip(message)


@pytest.fixture(scope="module")
def chromium():
    path = shutil.which("chromium") or shutil.which("chromium-browser")
    if path is None:
        _missing("chromium", "install it with `apt-get install -y chromium`")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        _missing("playwright", "pip install playwright")
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=path, args=CHROMIUM_ARGS, headless=True)
        # a browser that is already running, as a user's is: its GPU process (here the software
        # renderer) started by a WebGL page once; nothing of the viewer is cached
        warm = browser.new_page()
        warm.set_content("<canvas id=c></canvas>")
        warm.evaluate("document.getElementById('c').getContext('webgl2').clear(16384)")
        warm.close()
        yield browser
        browser.close()


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A NeRF trained for a few seconds on the built-in shapes scene."""
    from nerf_edu.train import TrainConfig, train

    out = tmp_path_factory.mktemp("view") / "run"
    config = TrainConfig(scene="shapes", model="nerf", scene_size=32, n_coarse=16, n_fine=0,
                         width=32, depth=2, batch_rays=256, steps=150, eval_every=150,
                         eval_views=1)
    train(config, out=out, show_progress=False)
    return out


@pytest.fixture(scope="module")
def viewer(run_dir):
    from nerf_edu.view.scene import RunScene
    from nerf_edu.view.viewer import Viewer

    scene = RunScene.open(run_dir, device="cpu")
    v = Viewer(scene, port=0, log=lambda *a: None)
    yield v
    v.close()


#: Stamps (Date.now(), width, height) of every image the page uploads as a WebGL texture: a
#: background image is uploaded in the frame that first draws it.
STAMP_UPLOADS = """
window.__uploads = [];
for (const C of [WebGLRenderingContext, WebGL2RenderingContext]) {
  for (const name of ['texImage2D', 'texSubImage2D']) {
    const original = C.prototype[name];
    C.prototype[name] = function (...args) {
      const src = args[args.length - 1];
      if (src instanceof HTMLImageElement)
        window.__uploads.push([Date.now(), src.naturalWidth, src.naturalHeight]);
      return original.apply(this, args);
    };
  }
}
"""


class Page:
    """One browser page on the viewer: the background images its websocket received and the
    page drew, and every image the viewer sent it (with its pixels)."""

    def __init__(self, chromium, viewer) -> None:
        self.page = chromium.new_page(viewport=VIEWPORT, device_scale_factor=1)
        self.page.add_init_script(HIDE_DOM)
        self.page.add_init_script(STAMP_UPLOADS)
        self._frames: list[tuple[float, bytes]] = []
        self.page.on("websocket", lambda ws: ws.on("framereceived", self._frame))
        self.viewer = viewer
        self.sent: list = []  # (Frame, uint8 pixels) of every image the viewer sent
        record = viewer._record

        def keep(frame, pixels) -> None:
            self.sent.append((frame, pixels))
            record(frame, pixels)

        viewer._record = keep

    def _frame(self, payload) -> None:
        if isinstance(payload, (bytes, bytearray)):  # decoded later, not while measuring
            self._frames.append((time.perf_counter(), bytes(payload)))

    @property
    def received(self) -> list[float]:
        """When the websocket received each message window that holds a background image."""
        return [t for t, payload in self._frames if _has_background(payload)]

    def drawn(self) -> list[tuple[float, int, int]]:
        """``(time.time(), width, height)`` of each background image the page drew."""
        sizes = {(f.width, f.height) for f, _ in [self.viewer.preview, *self.sent]}
        return [(t / 1000, w, h) for t, w, h in self.page.evaluate("window.__uploads")
                if (w, h) in sizes]

    def screenshot(self) -> np.ndarray:
        from PIL import Image

        png = self.page.screenshot(clip=self.canvas_box())
        return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.float32) / 255

    def canvas_box(self) -> dict:
        return self.page.locator("canvas").first.bounding_box()

    def client_view(self):
        clients = self.viewer.clients()
        assert len(clients) == 1, f"expected one connected browser, got {len(clients)}"
        return clients[0]


def _has_background(payload: bytes) -> bool:
    """Whether one websocket frame of viser (zstd-compressed msgpack) holds a background
    image."""
    import msgspec
    import zstandard

    try:
        size, packed = (int.from_bytes(payload[i:i + 8], "little") for i in (0, 8))
        inner = zstandard.ZstdDecompressor().decompress(payload[16:16 + packed],
                                                        max_output_size=size)
        messages = msgspec.msgpack.decode(inner)["messages"]
    except Exception:  # noqa: BLE001 - not a message window
        return False
    return any(m.get("type") == "BackgroundImageMessage" for m in messages)


def _shows(shot: np.ndarray, image: np.ndarray) -> bool:
    """Whether the screenshot shows ``image`` (uint8, any size; the browser stretches it over
    the canvas): much closer to it than to a blank white canvas, and the image is not blank."""
    h, w = shot.shape[:2]
    ys = np.minimum((np.arange(h) + 0.5) * image.shape[0] / h, image.shape[0] - 1).astype(int)
    xs = np.minimum((np.arange(w) + 0.5) * image.shape[1] / w, image.shape[1] - 1).astype(int)
    expected = image[ys][:, xs].astype(np.float32) / 255
    blank = float(np.abs(expected - 1).mean())
    if blank < 0.03 or float(expected.std()) < 0.02:
        return False
    return float(np.abs(shot - expected).mean()) < 0.5 * float(np.abs(shot - 1).mean())


def _wait_for_rest(page: Page, timeout: float = 90.0):
    """Wait until the browser's camera has its finest level (a PNG of the whole canvas);
    the client's view then."""
    deadline = time.perf_counter() + timeout
    while time.perf_counter() < deadline:
        cv = page.client_view()
        view = cv.read_view()
        shown = cv.shown
        if (view is not None and shown.key == view.key and shown.levels
                and shown.level == shown.levels - 1):
            return cv, view
        page.page.wait_for_timeout(100)
    raise AssertionError(f"no finest level within {timeout:.0f} s")


@pytest.fixture(scope="module")
def opened(chromium, viewer):
    """A page opened on the viewer, watched frame by frame (the compositor's screencast) from
    ``page.goto`` until a frame shows an image the viewer rendered."""
    import base64

    from PIL import Image

    page = Page(chromium, viewer)
    cdp = page.page.context.new_cdp_session(page.page)
    frames, acks = [], []

    def on_frame(event) -> None:
        frames.append((event["metadata"]["timestamp"], event["data"]))
        acks.append(event["sessionId"])

    cdp.on("Page.screencastFrame", on_frame)
    cdp.send("Page.startScreencast", {"format": "png", "everyNthFrame": 1})
    t0, p0 = time.time(), time.perf_counter()
    page.page.goto(viewer.url + "&fixedDpr=1", wait_until="commit")
    seen, checked = None, 0
    while seen is None and time.time() - t0 < 20:
        while acks:
            cdp.send("Page.screencastFrameAck", {"sessionId": acks.pop(0)})
        images = [viewer.preview[1]] + [pixels for _, pixels in page.sent]
        while images and checked < len(frames):
            stamp, data = frames[checked]
            checked += 1
            shot = Image.open(io.BytesIO(base64.b64decode(data))).convert("RGB")
            shot = np.asarray(shot, dtype=np.float32) / 255
            if any(_shows(shot, img) for img in images):
                seen = stamp - t0
                break
        page.page.wait_for_timeout(10)
    cdp.send("Page.stopScreencast")
    drawn = page.drawn()
    first = page.sent[0][0] if page.sent else None
    times = {"seen": seen, "drawn": drawn[0][0] - t0 if drawn else None,
             "sent": None if first is None else first.time - p0}
    yield page, times, first
    page.page.close()


def test_first_image_within_2_s(opened):
    page, times, first = opened
    assert first is not None, "the viewer sent no image"
    drawn = "never" if times["drawn"] is None else f"{times['drawn']:.2f} s"
    seen = "never" if times["seen"] is None else f"{times['seen']:.2f} s"
    print(f"\n(i) after page.goto: first render drawn by the page {drawn}, first screen "
          f"frame showing a render {seen}; the page's own first image sent {times['sent']:.2f} "
          f"s ({first.width}x{first.height}, {1000 * first.seconds:.0f} ms render)")
    assert times["seen"] is not None, "no rendered image appeared on the page within 20 s"
    assert times["seen"] <= 2.0, f"first image on the page after {times['seen']:.2f} s (> 2 s)"


def test_updates_while_moving(opened, viewer):
    page = opened[0]
    box = page.canvas_box()
    cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    mouse = page.page.mouse
    mouse.move(cx, cy)
    mouse.down()
    sent0 = len(page.sent)
    t0, w0 = time.perf_counter(), time.time()
    seconds, angle = 4.0, 0.0
    while time.perf_counter() - t0 < seconds:  # orbit: drag along a figure of eight
        angle += 0.15
        mouse.move(cx + 80 * math.sin(angle), cy + 30 * math.sin(2 * angle), steps=1)
        page.page.wait_for_timeout(50)  # 20 mouse moves a second
    t1, w1 = time.perf_counter(), time.time()
    mouse.up()
    skip = 0.5  # from half a second into the drag
    received = [t for t in page.received if t0 + skip <= t <= t1]
    drawn = [t for t, _, _ in page.drawn() if w0 + skip <= t <= w1]
    moves = [f for f, _ in page.sent[sent0:] if f.kind == "move"]
    sizes = sorted({(f.width, f.height) for f in moves}, key=lambda wh: wh[0] * wh[1])
    ms = np.median([1000 * f.seconds for f in moves]) if moves else float("nan")
    rate = len(drawn) / (t1 - t0 - skip)
    print(f"\n(ii) camera orbiting for {t1 - t0:.1f} s: the page drew {rate:.1f} new images/s "
          f"(its websocket received {len(received) / (t1 - t0 - skip):.1f}/s); the viewer "
          f"rendered {len(moves)} coarse frames, median {ms:.0f} ms, from "
          f"{sizes[0] if sizes else '-'} to {sizes[-1] if sizes else '-'} pixels")
    assert moves, "the camera moved but no coarse frame was rendered"
    assert rate >= 5, f"{rate:.1f} updates/s while the camera moves (< 5)"


def test_view_at_rest_matches_render(opened, viewer):
    page = opened[0]
    viewer.set_overlays(False)  # the training cameras and the box off: the render alone
    cv, view = _wait_for_rest(page)
    page.page.wait_for_timeout(600)  # the browser draws the PNG
    assert cv.read_view().key == view.key
    shot = page.screenshot()
    expected = viewer.scene.render(view.c2w, view.k)
    assert shot.shape == expected.shape, (shot.shape, expected.shape)
    score = psnr(shot, expected)
    print(f"\n(iii) view at rest ({view.k.w}x{view.k.h}, PNG) vs RunScene.render of the same "
          f"camera: PSNR {score:.2f} dB")
    assert score >= 35.0

    # The browser's camera set to a test camera of the run: the view is the renderer's image of
    # that camera (the camera conversion, checked against the dataset's own convention).
    from nerf_edu.view.viewer import fov_of, intrinsics_from_fov, viser_from_c2w

    c2w, k = viewer.scene.cameras("test")[0][2], viewer.scene.cameras("test")[1][2]
    position, wxyz = viser_from_c2w(c2w)
    cam = cv.client.camera
    cam.fov = fov_of(k)
    cam.position = position
    cam.wxyz = wxyz
    deadline = time.perf_counter() + 10
    while np.abs(cv.read_view().c2w - c2w).max() > 1e-4 and time.perf_counter() < deadline:
        page.page.wait_for_timeout(50)
    cv, view = _wait_for_rest(page)
    assert np.abs(view.c2w - c2w).max() < 1e-4, "the browser's camera is not the test camera"
    page.page.wait_for_timeout(600)
    shot = page.screenshot()
    canvas_k = intrinsics_from_fov(fov_of(k), view.k.w, view.k.h)
    expected = viewer.scene.render(c2w, canvas_k)
    score = psnr(shot, expected)
    print(f"(iii) browser camera set to test view 2: PSNR {score:.2f} dB against the run's "
          "render of that camera")
    assert score >= 35.0
