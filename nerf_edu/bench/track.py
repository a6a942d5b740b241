"""``nerf-edu bench track``: the face tracker (Chapter 8) against the truth, and the avatar it
feeds.

**A video with known answers.** The ICT head rendered by the package on a random sequence
(:func:`nerf_edu.avatar.ict.make_ict_scene`, the full model from ``../shared/data/ict_face``)
and composited over a wall (:func:`nerf_edu.track.truth.render_video`) is tracked twice — the
landmark fit alone, and with the photometric refinement — with the scene's focal length given.
Each is scored against the true meshes (:func:`~nerf_edu.track.truth.compare_with_truth`):
RMS distance over the face, rotation error, and the inconsistency (the part of the error that
changes from frame to frame). Then the avatar trainer trains on the true folder and on both
tracked ones for the same seconds: what tracking error costs in test PSNR.

**The real video.** ``../shared/data/video/wojtek.mp4`` (or ``$NERF_EDU_VIDEO``) is tracked at
256² with the command line's defaults (``nerf-edu track VIDEO --out DIR --size 256``), and the
avatar trained on it with ``nerf-edu train --data DIR``'s (a time budget): seconds per stage,
landmark reprojection error, test PSNR over the whole frame and inside the matte, against the
answers that need no model (the last training frame for every test frame, the mean training
frame). The full size is the acceptance run of the tracker, and trains both maps into the
canonical space; ``--fast`` (:func:`sizes`) tracks every tenth frame at 128² and trains the
affine map for 40 s.

Records: ``kind="synthetic"`` (one per tracker variant: errors, seconds), ``kind="avatar"``
(one per training: ``data`` = truth | landmarks | refined | video), ``kind="video"`` (the real
video's tracking: seconds per stage and per frame, reprojection error).
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np

from nerf_edu.instrument import Report

__all__ = ["COLUMNS", "plot", "run", "sizes", "video_path"]

COLUMNS = ["method", "frames", "rms_mm", "rotation_deg", "inconsistency_mm",
           "reprojection_px", "psnr", "psnr_mask", "baseline_last_psnr", "seconds",
           "seconds_per_frame"]


def sizes(fast: bool) -> dict:
    """The only thing ``--fast`` changes: frames, image sizes, training seconds and which maps
    are trained on the video."""
    if fast:
        return {"synthetic_frames": 24, "synthetic_size": 256, "avatar_seconds": 25.0,
                "video_every": 10, "video_size": 128, "video_seconds": 40.0,
                "deformations": ("affine",)}
    return {"synthetic_frames": 100, "synthetic_size": 256, "avatar_seconds": 240.0,
            "video_every": 1, "video_size": 256, "video_seconds": None,
            "deformations": ("affine", "insta")}


def shared_data() -> Path:
    return Path(os.environ.get("NERF_EDU_SHARED_DATA",
                               Path(__file__).resolve().parents[2].parent / "shared" / "data"))


def ict_path() -> Path:
    return shared_data() / "ict_face" / "ict_face_full.npz"


def video_path() -> Path:
    return Path(os.environ.get("NERF_EDU_VIDEO", shared_data() / "video" / "wojtek.mp4"))


def _train(data: Path, seconds: float | None, run_dir: Path, **options) -> dict:
    """The avatar trainer on ``data`` for ``seconds`` (None: ``nerf-edu train --data``'s own
    budget) into ``run_dir``: its final record with the trivial baselines."""
    from nerf_edu.avatar.config import DATA_SECONDS, AvatarConfig
    from nerf_edu.avatar.train import train_avatar, trivial_baselines

    config = AvatarConfig(data=str(data), steps=10**9,
                          max_seconds=seconds if seconds is not None else DATA_SECONDS,
                          **options)
    result = train_avatar(config, out=run_dir, show_progress=False)
    final = dict(result.final)
    final.update(trivial_baselines(result.data.train, result.data.test))
    result.data.close()
    return final


def _avatar_record(data: str, final: dict, run_dir: Path, **extra) -> dict:
    return {"method": f"avatar on {data}", "kind": "avatar", "data": data,
            "frames": final["frames"], "psnr": final["psnr"],
            "psnr_mask": final["psnr_mask"], "ssim": final["ssim"],
            "baseline_last_psnr": final["baseline_last_psnr"],
            "baseline_mean_psnr": final["baseline_mean_psnr"],
            "seconds": final["elapsed_seconds"], "step": final["step"],
            "run_dir": str(run_dir), **extra}


def run_synthetic(fast: bool = False, work: Path | None = None) -> Report:
    """The rendered video: tracked (landmarks alone, refined), scored against the truth, and
    the avatar trained on the truth and on both (records ``synthetic`` and ``avatar``)."""
    import json

    from nerf_edu.avatar.ict import make_ict_scene, read_ict_model
    from nerf_edu.track.pipeline import track_video
    from nerf_edu.track.truth import compare_with_truth, render_video

    report = Report("track")
    size = sizes(fast)
    ict = ict_path()
    if not ict.is_file():
        report.notes.append(f"ICT face model not found at {ict}; nothing measured")
        return report
    work = Path(work or tempfile.mkdtemp(prefix="nerf-edu-bench-track-"))
    model = read_ict_model(ict)
    n = size["synthetic_frames"]
    n_test = max(2, n // 7)
    scene = make_ict_scene(work / "scene", ict, size=size["synthetic_size"], n_frames=n,
                           n_test=n_test, n_val=min(3, n_test), show_progress=False)
    frames = render_video(scene, work / "frames")
    focal = json.loads((scene / "transforms_train.json").read_text())["fl_x"]
    folders = {"truth": scene}
    for variant, refine in (("landmarks", False), ("refined", True)):
        start = time.perf_counter()
        result = track_video(frames, work / variant, size=size["synthetic_size"], ict=ict,
                             focal=focal, test_frames=n_test, refine=refine,
                             show_progress=False, log=lambda *_: None)
        seconds = time.perf_counter() - start
        errors = compare_with_truth(work / variant, scene, model)
        folders[variant] = work / variant
        report.add({"method": f"tracker ({variant}) vs truth", "kind": "synthetic",
                    "data": variant, "frames": result.frames,
                    "rms_mm": float(np.median(errors["rms_mm"])),
                    "rotation_deg": float(np.median(errors["rotation_deg"])),
                    "rotation_max_deg": float(errors["rotation_deg"].max()),
                    "inconsistency_mm": errors["inconsistency_mm"],
                    "reprojection_px": result.median_error_px, "seconds": seconds,
                    "seconds_per_frame": seconds / result.frames, "folder": str(work / variant),
                    **{f"{k}_seconds": v for k, v in result.seconds.items()}})
    for data, root in folders.items():
        run_dir = work / "runs" / data
        report.add(_avatar_record(data, _train(root, size["avatar_seconds"], run_dir), run_dir,
                                  source="rendered video"))
    return report


def run_video(fast: bool = False, work: Path | None = None) -> Report:
    """The real video tracked with the command line's defaults and the avatar trained on it
    with ``nerf-edu train --data``'s, with each map into the canonical space (records ``video``
    and ``avatar``). ``--fast``: every tenth frame (the whole sequence's motion in fewer
    frames), smaller, 40 s of training, the affine map only."""
    from nerf_edu.track.pipeline import track_video
    from nerf_edu.track.video import open_frames

    report = Report("track")
    size = sizes(fast)
    video = video_path()
    if not video.is_file() or not ict_path().is_file():
        report.notes.append(f"video {video} or ICT model {ict_path()} not found; the real video "
                            f"is not measured")
        return report
    work = Path(work or tempfile.mkdtemp(prefix="nerf-edu-bench-track-"))
    source: Path = video
    if size["video_every"] > 1:  # every n-th frame only, as a folder
        from PIL import Image

        source = work / "video-frames"
        source.mkdir(parents=True, exist_ok=True)
        for i, rgb in open_frames(video):
            if i % size["video_every"] == 0:
                Image.fromarray(rgb).save(source / f"{i:05d}.png")
    start = time.perf_counter()
    result = track_video(source, work / "video", size=size["video_size"], ict=ict_path(),
                         show_progress=False, log=lambda *_: None)
    seconds = time.perf_counter() - start
    report.add({"method": "tracker on the video", "kind": "video", "data": "video",
                "frames": result.frames,
                "reprojection_px": result.median_error_px, "seconds": seconds,
                "seconds_per_frame": seconds / result.frames, "folder": str(work / "video"),
                **{f"{k}_seconds": v for k, v in result.seconds.items()}})
    for deformation in size["deformations"]:
        run_dir = work / "runs" / f"video-{deformation}"
        final = _train(work / "video", size["video_seconds"], run_dir, deformation=deformation)
        report.add(_avatar_record("video" if deformation == "affine" else "video, insta map",
                                  final, run_dir, deformation=deformation, track_seconds=seconds))
    best = report.where(kind="avatar", deformation="affine")[0]
    report.notes.append(f"real video: tracked in {seconds:.0f} s, test PSNR {best['psnr']:.2f} "
                        f"dB (the last training frame: {best['baseline_last_psnr']:.2f} dB)")
    return report


def run(fast: bool = False) -> Report:
    report = run_synthetic(fast)
    video = run_video(fast)
    report.extend(video.records)
    report.notes.extend(video.notes)
    return report


def plot(report: Report, path: str | Path | None = None):
    """Left: the tracker's errors on the rendered video, landmarks alone and refined. Right:
    test PSNR of the avatar on the true meshes, on each tracked sequence and on the real
    video, beside the last-training-frame answer."""
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(9.5, 3.6))
    syn = report.where(kind="synthetic")
    x = np.arange(3)
    for k, r in enumerate(syn):
        ax.bar(x + 0.38 * k - 0.19, [r["rms_mm"], r["inconsistency_mm"], r["rotation_deg"]],
               0.36, label=r["data"])
    ax.set_xticks(x, ["face RMS", "inconsistency", "rotation"])
    ax.set_xlabel("error measure")
    ax.set_ylabel("error against the true mesh [mm or deg]")
    ax.set_title("tracking a rendered video")
    ax.legend(fontsize=8)
    av = report.where(kind="avatar")
    bx.bar(range(len(av)), [r["psnr"] for r in av], 0.6, label="avatar")
    bx.plot(range(len(av)), [r["baseline_last_psnr"] for r in av], "k_", ms=22,
            label="last training frame")
    bx.set_xticks(range(len(av)), [r["data"] for r in av])
    bx.set_ylabel("test PSNR [dB]")
    bx.set_xlabel("meshes the avatar trained on [data]")
    bx.set_title("what tracking costs the avatar")
    bx.legend(fontsize=8)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=110)
    return fig
