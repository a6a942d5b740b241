"""Chapter 8: a face tracker that turns a video into the avatar's input (`nerf-edu track`).

The stages, one module each, in the order they run:

- :mod:`~nerf_edu.track.video` — the frames of a video file or a folder of images;
- :mod:`~nerf_edu.track.landmarks` — mediapipe's 478 landmarks of one face per frame, read on
  a crop around it (a small head in a large frame), a tiled detector to find it;
- :mod:`~nerf_edu.track.crop` — one steady square crop for the sequence: a fixed camera;
- :mod:`~nerf_edu.track.correspond` — where each landmark lies on the ICT model, found by
  rendering the model and reading the detector's answers back off the known mesh;
- :mod:`~nerf_edu.track.fit` — the model fitted to the landmarks: focal length, a pose per
  frame, one identity, bounded expressions per frame (joint Gauss–Newton, banded);
- :mod:`~nerf_edu.track.refine` — the poses and expressions refined photometrically;
- :mod:`~nerf_edu.track.matte` — the person's matte, the torso taken off;
- :mod:`~nerf_edu.track.pipeline` — all of it, writing INSTA's layout;
- :mod:`~nerf_edu.track.truth` — how far a tracked sequence is from the truth of a video the
  package rendered itself.

It stands on :mod:`nerf_edu.avatar` (the INSTA writer, the ICT model, the mesh renderer); no
trainer imports it — training reads INSTA folders, whoever wrote them. mediapipe and OpenCV
(the ``track`` extra) are imported where they are used, so ``nerf_edu.track`` imports without
them.

>>> from nerf_edu.track import track_video, fit_sequence, FitConfig
"""

from nerf_edu.track.fit import FitConfig, FitResult, LandmarkModel, fit_sequence
from nerf_edu.track.pipeline import TrackResult, find_ict_model, track_video
from nerf_edu.track.video import TrackError, open_frames

__all__ = ["FitConfig", "FitResult", "LandmarkModel", "TrackError", "TrackResult",
           "find_ict_model", "fit_sequence", "open_frames", "track_video"]
