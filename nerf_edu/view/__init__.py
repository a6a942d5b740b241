"""Looking at a trained run: any camera (:class:`RunScene`), a live viewer in the browser,
camera-path videos and a mesh of the density field."""

from nerf_edu.view.scene import RunScene, look_at_c2w

__all__ = ["RunScene", "look_at_c2w"]
