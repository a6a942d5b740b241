"""``nerf-edu bench poses``: ``nerf-edu poses`` (structure from motion with COLMAP) on the real
fox capture's 50 photos, against the poses instant-ngp ships with it.

**Poses.** The photos in ``../shared/data/fox/images`` (or ``$NERF_EDU_FOX/images``, or
``$NERF_EDU_SHARED_DATA/fox/images``) go through :func:`nerf_edu.capture.estimate_poses` with
the command line's defaults (``nerf-edu poses FOX/images --out DIR``). Its frames are matched to
the shipped ``transforms.json`` by file name; after the similarity that best maps the estimated
camera centres onto the shipped ones (:func:`nerf_edu.capture.align_poses`, Umeyama), the
rotation error of each camera (:func:`~nerf_edu.capture.rotation_errors_deg`) and its centre
error (as a share of the shipped cameras' mean distance from their centroid) are recorded,
with the registered share, the mean reprojection error, the number of points, the focal
length against the shipped one and the seconds of each stage.

**Training** (full size only; ``--fast`` skips it, and ``$NERF_EDU_BENCH_POSES_SECONDS``
sets its seconds, 600 by default, 0 to skip it): ``--model ngp --downscale 8`` as ``bench fox``
trains it, for the same seconds on the estimated poses and on the shipped ones, with the same
training and test images (the shipped file's holdout, written into the estimated file's split
lists), then the test PSNR of each — what the estimated poses cost against the shipped ones.

``$NERF_EDU_BENCH_POSES_KEEP``, a new or empty folder, keeps what is otherwise thrown away:
the estimated dataset in ``fox-poses/`` and the two run folders in ``runs/estimated`` and
``runs/shipped`` (to look at with ``nerf-edu view``, ``render --path`` or ``export --mesh``).

Records: ``kind="poses"`` (one; ``per_frame`` lists each matched frame's rotation and centre
error), ``kind="curve"`` and ``kind="test"`` (per training, ``poses`` = estimated | shipped).
``--fast`` runs SIFT on images of at most 800 px instead of 1600.
"""

from __future__ import annotations

import json
import os
import tempfile
import warnings
from pathlib import Path

import numpy as np

from nerf_edu.instrument import Report

__all__ = ["COLUMNS", "RECORD", "fox_root", "plot", "run", "sizes"]

COLUMNS = ["method", "kind", "poses", "registered", "images", "reprojection_px", "points",
           "rotation_median_deg", "rotation_max_deg", "centre_median", "focal_error_pct",
           "psnr", "ssim", "step", "seconds"]

# The committed full-size record, which Chapter 6 reads (regenerate it with
# ``nerf-edu bench poses --json nerf_edu/bench/records/poses.json --plot …/poses.png``).
RECORD = Path(__file__).resolve().parent / "records" / "poses.json"


def sizes(fast: bool) -> dict:
    """What ``--fast`` changes: SIFT's image size, and no training."""
    seconds = float(os.environ.get("NERF_EDU_BENCH_POSES_SECONDS", 600))
    if fast:
        return {"max_image_size": 800, "train_seconds": 0.0, "downscale": 8}
    return {"max_image_size": 1600, "train_seconds": seconds, "downscale": 8}


def fox_root() -> Path:
    """The fox capture: ``$NERF_EDU_FOX``, else ``$NERF_EDU_SHARED_DATA/fox``, else
    ``../shared/data/fox`` beside the project."""
    if os.environ.get("NERF_EDU_FOX"):
        return Path(os.environ["NERF_EDU_FOX"])
    shared = os.environ.get("NERF_EDU_SHARED_DATA")
    if shared:
        return Path(shared) / "fox"
    return Path(__file__).resolve().parents[2].parent / "shared" / "data" / "fox"


def _shipped_poses(root: Path) -> dict[str, np.ndarray]:
    doc = json.loads((root / "transforms.json").read_text())
    return {Path(f["file_path"]).name: np.asarray(f["transform_matrix"], dtype=np.float64)
            for f in doc["frames"] if (root / f["file_path"]).is_file()}


def compare_poses(estimated: Path, shipped: Path) -> tuple[dict, list[dict]]:
    """Estimated (a dataset written by ``nerf-edu poses``) against shipped poses, frames
    matched by file name: the summary and one entry per matched frame (its rotation error,
    centre error as a share of the shipped cameras' spread, and both centres)."""
    from nerf_edu.capture import align_poses, rotation_errors_deg

    doc = json.loads((estimated / "transforms.json").read_text())
    est = {Path(f["file_path"]).name: np.asarray(f["transform_matrix"]) for f in doc["frames"]}
    ref = _shipped_poses(shipped)
    names = sorted(set(est) & set(ref))
    e = np.stack([est[n] for n in names])
    r = np.stack([ref[n] for n in names])
    scale, rot, t = align_poses(e, r)
    rot_err = rotation_errors_deg(e, r, rot)
    centres = scale * e[:, :3, 3] @ rot.T + t
    spread = float(np.linalg.norm(r[:, :3, 3] - r[:, :3, 3].mean(axis=0), axis=1).mean())
    centre_err = np.linalg.norm(centres - r[:, :3, 3], axis=1) / spread
    shipped_doc = json.loads((shipped / "transforms.json").read_text())
    focal = 100 * (doc["fl_x"] / float(shipped_doc["fl_x"]) - 1)
    summary = {"matched": len(names), "rotation_median_deg": float(np.median(rot_err)),
               "rotation_max_deg": float(rot_err.max()),
               "centre_median": float(np.median(centre_err)),
               "centre_max": float(centre_err.max()), "focal_error_pct": float(focal),
               "alignment_scale": scale}
    frames = [{"frame": n, "rotation_deg": float(a), "centre": float(c),
               "x_est": float(p[0]), "y_est": float(p[1]), "x_ref": float(q[0]),
               "y_ref": float(q[1])}
              for n, a, c, p, q in zip(names, rot_err, centre_err, centres, r[:, :3, 3],
                                       strict=True)]
    return summary, frames


def _same_split(estimated: Path, shipped_data) -> list[str]:
    """Give the estimated file the shipped dataset's train / val / test images (by file name,
    those that were registered); returns the names of held-out images that were not."""
    path = estimated / "transforms.json"
    doc = json.loads(path.read_text())
    ours = {Path(f["file_path"]).name: f["file_path"] for f in doc["frames"]}
    lost = []
    for split in ("train", "val", "test"):
        names = [f.name for f in shipped_data.splits[split].files]
        lost += [n for n in names if n not in ours and split != "train"]
        doc[f"{split}_filenames"] = [ours[n] for n in names if n in ours]
    path.write_text(json.dumps(doc, indent=2) + "\n")
    return lost


def _train(root: Path, poses: str, size: dict, data, out: Path | None = None) -> list[dict]:
    from nerf_edu.train import TrainConfig, evaluate, train

    config = TrainConfig(data=str(root), model="ngp", downscale=size["downscale"], steps=10**9,
                         max_seconds=size["train_seconds"], eval_every=100,
                         background="black", device="cpu")
    result = train(config, out=out, dataset=data, show_progress=False)
    test = evaluate(result.fields, data.test, data.aabb, config, background=data.background)
    curve = [dict(r, kind="curve", poses=poses) for r in result.history]
    return curve + [{"method": config.method, "kind": "test", "poses": poses,
                     "psnr": test["psnr"], "ssim": test["ssim"], "views": test["views"],
                     "step": result.final["step"], "seconds": result.train_seconds,
                     "elapsed_seconds": result.final["elapsed_seconds"],
                     "aabb_scale": data.aabb_scale}]


def run(fast: bool = False) -> Report:
    from nerf_edu.capture import estimate_poses
    from nerf_edu.data import DatasetWarning, load_transforms

    report = Report("poses")
    root = fox_root()
    if not (root / "transforms.json").is_file() or not (root / "images").is_dir():
        report.notes.append(f"fox capture not found at {root}; nothing measured")
        return report
    try:
        import pycolmap
    except ImportError:
        report.notes.append('pycolmap is not installed (pip install -e ".[capture]"); '
                            "nothing measured")
        return report
    size = sizes(fast)
    keep = os.environ.get("NERF_EDU_BENCH_POSES_KEEP")
    if keep and Path(keep).exists() and any(Path(keep).iterdir()):
        raise SystemExit(f"NERF_EDU_BENCH_POSES_KEEP={keep} holds files already; name a new or "
                         "empty folder")
    with tempfile.TemporaryDirectory(prefix="nerf-edu-bench-poses-") as tmp:
        base = Path(keep) if keep else Path(tmp)
        out = base / "fox-poses"
        result = estimate_poses(root / "images", out, max_image_size=size["max_image_size"],
                                show_progress=False)
        summary, frames = compare_poses(out, root)
        report.add({"method": f"colmap (pycolmap {pycolmap.__version__})", "kind": "poses",
                    "registered": result.n_registered, "images": result.n_images,
                    "registered_fraction": result.n_registered / result.n_images,
                    "reprojection_px": result.reprojection_error, "points": result.n_points,
                    **summary, "seconds": sum(result.seconds.values()),
                    **{f"seconds_{k}": v for k, v in result.seconds.items()},
                    "max_image_size": size["max_image_size"], "aabb_scale": result.aabb_scale,
                    "unregistered": result.unregistered, "pair_check": result.check,
                    "per_frame": frames})
        # the record names no folder of this machine ("fox-poses" for the dataset, "fox")
        report.notes.append(result.summary().replace("\n", "; ").replace(str(out), out.name))
        report.notes.append(
            f"against the shipped poses ({summary['matched']} frames matched by name, after a "
            f"similarity): rotation error median {summary['rotation_median_deg']:.3f} deg, max "
            f"{summary['rotation_max_deg']:.3f} deg; centre error median "
            f"{100 * summary['centre_median']:.2f} % of the cameras' spread; fl_x "
            f"{summary['focal_error_pct']:+.2f} % from the shipped one")
        if size["train_seconds"] <= 0:
            report.notes.append("training skipped (--fast, or NERF_EDU_BENCH_POSES_SECONDS=0)")
            return report
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", DatasetWarning)
            shipped = load_transforms(root, downscale=size["downscale"], background="black")
        report.notes.extend(str(w.message).replace(str(root), root.name) for w in caught)
        lost = _same_split(out, shipped)
        if lost:
            report.notes.append(f"held-out images not registered, left out of the estimated "
                                f"poses' test: {', '.join(lost)}")
        estimated = load_transforms(out, downscale=size["downscale"], background="black")
        for poses, data, folder in (("estimated", estimated, out), ("shipped", shipped, root)):
            report.extend(_train(folder, poses, size, data,
                                 out=base / "runs" / poses if keep else None))
        tests = {r["poses"]: r for r in report.where(kind="test")}
        report.notes.append(
            f"ngp, {size['train_seconds']:.0f} s, downscale {size['downscale']}: test PSNR "
            f"{tests['estimated']['psnr']:.2f} dB on the estimated poses, "
            f"{tests['shipped']['psnr']:.2f} dB on the shipped ones "
            f"({tests['estimated']['psnr'] - tests['shipped']['psnr']:+.2f} dB)")
    return report


def plot(report: Report, path: str | Path | None = None):
    """Left: the camera centres seen from above, shipped and estimated (aligned); middle: the
    rotation error of each frame; right (when trained): validation PSNR against seconds on
    the estimated and the shipped poses."""
    import matplotlib.pyplot as plt

    poses = report.where(kind="poses")
    frames = poses[0].get("per_frame", []) if poses else []
    curves = report.where(kind="curve")
    n = 3 if curves else 2
    fig, axes = plt.subplots(1, n, figsize=(4.3 * n, 4.0))
    ax = axes[0]
    if frames:
        ax.plot([r["x_ref"] for r in frames], [r["y_ref"] for r in frames], "o", ms=5,
                mfc="none", label="shipped")
        ax.plot([r["x_est"] for r in frames], [r["y_est"] for r in frames], "x", ms=4,
                label="estimated, aligned")
        ax.set_aspect("equal", adjustable="datalim")
        ax.legend(fontsize=7)
    ax.set_xlabel("x [shipped scene units]")
    ax.set_ylabel("y [shipped scene units]")
    ax.set_title("fox camera centres (top view)", fontsize=9)
    ax = axes[1]
    if frames:
        err = [r["rotation_deg"] for r in frames]
        ax.bar(range(len(err)), err, color="tab:blue")
        ax.axhline(float(np.median(err)), color="k", ls="--", lw=1,
                   label=f"median {np.median(err):.3f} deg")
        ax.legend(fontsize=7)
    ax.set_xlabel("frame, by file name [index]")
    ax.set_ylabel("rotation error [deg]")
    ax.set_title("after the similarity alignment", fontsize=9)
    if curves:
        ax = axes[2]
        for poses in ("estimated", "shipped"):
            rows = [r for r in curves if r["poses"] == poses]
            ax.plot([r["elapsed_seconds"] for r in rows], [r["psnr"] for r in rows], "o-",
                    ms=3, label=f"{poses} poses")
        for r in report.where(kind="test"):
            ax.plot([r["elapsed_seconds"]], [r["psnr"]], "k*", ms=9)
        ax.set_xlabel("seconds (training + periodic evaluations) [s]")
        ax.set_ylabel("held-out PSNR [dB]")
        ax.set_title("ngp on the fox (stars: test split)", fontsize=9)
        ax.legend(fontsize=7)
        ax.grid(True, alpha=0.3)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=110)
    return fig
