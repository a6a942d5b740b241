"""Chapter 7 benchmark: nearest-triangle queries per second (cKDTree + exact test vs brute
force vs trimesh), ground-truth frame generation time, the fraction of ray samples that
the 2.5 cm mesh-distance threshold drops, and the avatar trainer: held-out PSNR/SSIM against
CPU training time for the deformed avatar (expression fed to the mouth region, everywhere,
nowhere) and a static NeRF on the same frames (:func:`run_training`).

Speeds are reported as ratios measured in one run (``speedup`` = brute seconds / method
seconds on the same points). ``error`` is the largest distance difference from brute force
(metres; 0 means identical).
"""

from __future__ import annotations

import numpy as np

from nerf_edu.instrument import Report, Stopwatch, measure, record

COLUMNS = ["method", "mesh", "triangles", "queries", "seconds", "queries_per_s", "speedup",
           "error", "samples", "dropped", "step", "psnr", "ssim"]
TRAIN_COLUMNS = ["method", "scene", "step", "seconds", "psnr", "ssim", "samples_per_second",
                 "dropped_fraction", "params"]

#: The trainer variants the chapter compares: (label, model, expression conditioning).
VARIANTS = (("avatar, expression at the mouth", "avatar", "mouth"),
            ("avatar, expression everywhere", "avatar", "everywhere"),
            ("avatar, no expression", "avatar", "none"),
            ("static NeRF", "static", "none"))


def _meshes(fast: bool):
    from nerf_edu.avatar.head import make_head

    head = make_head(0)
    yield "procedural head", head.vertices, head.triangles
    from pathlib import Path

    shared = Path(__file__).resolve().parents[2].parent / "shared" / "data"
    if (shared / "bunny.obj").is_file():
        from nerf_edu.avatar.insta import read_obj

        v, f = read_obj(shared / "bunny.obj")
        yield "bunny", v, f
    npz = shared / "ict_face" / "ict_face_model.npz"
    if npz.is_file() and not fast:
        from nerf_edu.avatar.ict import load_ict_model

        m = load_ict_model(npz)
        yield "ICT head", m.vertices, m.triangles


def run(fast: bool = False) -> Report:
    """Everything the chapter measures: :func:`run_nearest` then :func:`run_training` (the
    deformed avatar with mouth conditioning and the static NeRF)."""
    report = run_nearest(fast)
    report.extend(run_training(fast, variants=VARIANTS[:1] + VARIANTS[-1:]).records)
    return report


def run_nearest(fast: bool = False) -> Report:
    """Nearest-triangle queries/s (kd-tree + exact vs brute force vs trimesh), ground-truth
    frame time, and the fraction of samples the mesh distance drops."""
    import trimesh

    from nerf_edu.avatar.deform import INSTA_DISTANCE_THRESHOLD_M, drop_far_samples
    from nerf_edu.avatar.nearest import NearestTriangle, nearest_triangle_brute

    report = Report("avatar")
    rng = np.random.default_rng(0)
    n = 500 if fast else 4000
    for name, v, f in _meshes(fast):
        scale = float(np.linalg.norm(v.max(0) - v.min(0)))
        pts = v[rng.integers(0, len(v), n)] + rng.normal(scale=0.03 * scale, size=(n, 3))
        with Stopwatch() as sw_build:
            index = NearestTriangle(v, f)
        t_tree = measure(index.query, pts, repeats=3 if fast else 5)
        n_brute = min(n, 300 if fast else 1000)
        t_brute = measure(nearest_triangle_brute, pts[:n_brute], v, f, repeats=1, warmup=0)
        brute_per_q = t_brute.min / n_brute
        ref = t_brute.value
        err = float(np.abs(t_tree.value.distance[:n_brute] - ref.distance).max())
        mesh = trimesh.Trimesh(v, f, process=False)
        t_tm = measure(trimesh.proximity.closest_point, mesh, pts, repeats=1, warmup=1)
        err_tm = float(np.abs(t_tm.value[1][:n_brute] - ref.distance).max())
        common = {"mesh": name, "triangles": len(f), "queries": n}
        report.add(record("kdtree+exact", seconds=t_tree.min, error=err,
                          queries_per_s=n / t_tree.min, speedup=brute_per_q * n / t_tree.min,
                          build_seconds=sw_build.seconds, tests_per_query=index.last_tests / n,
                          **common))
        report.add(record("brute force", seconds=brute_per_q * n, error=0.0,
                          queries_per_s=1 / brute_per_q, speedup=1.0, measured_queries=n_brute,
                          **common))
        report.add(record("trimesh.proximity", seconds=t_tm.min, error=err_tm,
                          queries_per_s=n / t_tm.min, speedup=brute_per_q * n / t_tm.min,
                          **common))
    # Ground truth frames and the mesh-distance skip along real camera rays.
    from nerf_edu.avatar.groundtruth import camera_rays, render_mesh
    from nerf_edu.avatar.head import make_head
    from nerf_edu.avatar.scene import frame_camera

    head = make_head(0)
    for size in ([64] if fast else [64, 128, 256]):
        K, c2w = frame_camera(head.vertices, size)
        t = measure(render_mesh, head.vertices, head.triangles, head.albedo, K, c2w,
                    repeats=3, warmup=1)
        report.add(record("ground-truth frame", seconds=t.min, size=size, supersample=2,
                          mesh="procedural head", triangles=len(head.triangles)))
    K, c2w = frame_camera(head.vertices, 32 if fast else 64)
    o, d = camera_rays(K, c2w)
    lo, hi = head.vertices.min(0), head.vertices.max(0)
    near = np.linalg.norm(c2w[:3, 3] - 0.5 * (lo + hi)) - 0.5 * np.linalg.norm(hi - lo)
    far = near + np.linalg.norm(hi - lo)
    ts = np.linspace(near, far, 64)
    samples = (o[:, None] + ts[None, :, None] * d[:, None]).reshape(-1, 3)
    with Stopwatch() as sw:
        res = NearestTriangle(head.vertices, head.triangles).query(
            samples, max_distance=INSTA_DISTANCE_THRESHOLD_M)
    _, dropped = drop_far_samples(res.distance, INSTA_DISTANCE_THRESHOLD_M)
    report.add(record("mesh-distance skip (2.5 cm)", seconds=sw.seconds, samples=len(samples),
                      dropped=dropped, mesh="procedural head", triangles=len(head.triangles)))
    report.notes.append("speedup = brute-force seconds per query / method seconds per query, "
                        "same points, same run; error = max |distance − brute| in mesh units")
    return report


def run_training(fast: bool = False, *, variants=VARIANTS, data: str | None = None,
                 scene: str = "built-in head", size: int | None = None, steps: int | None = None,
                 show_progress: bool = False, results: list | None = None,
                 **overrides) -> Report:
    """Train each of ``variants`` ((label, model, expression) triples) on the same frames
    and record test PSNR/SSIM against training seconds at every evaluation.

    ``data``: an INSTA folder (default: the built-in head); ``size``/``steps`` default to
    48 px / 300 steps (fast) or 64 px / 900 steps. Records: method, scene, step, seconds
    (training only, the one-off sample preparation is ``prepare_seconds``), psnr, ssim,
    samples (per step), samples_per_second, dropped_fraction, params, steps. ``results``: a
    list that receives each variant's :class:`~nerf_edu.avatar.train.AvatarResult`."""
    from nerf_edu.avatar.train import AvatarConfig, train_avatar

    size = size or (48 if fast else 64)
    steps = steps or (300 if fast else 900)
    report = Report("avatar-train")
    shared = None
    for label, model, expression in variants:
        cfg = AvatarConfig(data=data, scene_size=size, model=model, expression=expression,
                           steps=steps, eval_every=max(steps // 6, 1), **overrides)
        result = train_avatar(cfg, data=shared, show_progress=show_progress)
        shared = result.data  # the same prepared frames for every variant
        if results is not None:
            results.append(result)
        n_params = result.field.n_params()
        for rec in result.history:
            report.add({**rec, "method": label, "scene": scene, "params": n_params,
                        "steps": steps, "size": size})
    report.notes.append("PSNR/SSIM: mean over the test frames (novel expressions and poses), "
                        "full images over white; seconds = training time only (sample "
                        "preparation is prepare_seconds, once per scene, cached on disk)")
    return report


def plot_training(report: Report, path=None, title: str | None = None):
    """Test PSNR and SSIM against training seconds, one line per method (and scene)."""
    import matplotlib.pyplot as plt

    recs = [r for r in report.records if "psnr" in r and "step" in r]
    keys = list(dict.fromkeys((r["method"], r.get("scene", "")) for r in recs))
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for method, scene in keys:
        rs = [r for r in recs if r["method"] == method and r.get("scene", "") == scene]
        label = f"{method} ({scene})" if len({k[1] for k in keys}) > 1 else method
        axes[0].plot([r["seconds"] for r in rs], [r["psnr"] for r in rs], "o-", label=label)
        axes[1].plot([r["seconds"] for r in rs], [r["ssim"] for r in rs], "o-", label=label)
    axes[0].set_ylabel("test-frame PSNR [dB]")
    axes[1].set_ylabel("test-frame SSIM [dimensionless]")
    for ax in axes:
        ax.set_xlabel("CPU training time [s]")
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize=8)
    scenes = ", ".join(dict.fromkeys(k[1] for k in keys if k[1]))
    fig.suptitle(title or f"{scenes}: held-out frames (novel expressions and poses) vs "
                          "training time")
    fig.tight_layout()
    if path:
        fig.savefig(path, dpi=120)
    return fig


def plot(report: Report, path):
    import matplotlib.pyplot as plt

    if any("psnr" in r for r in report.records) and path:
        from pathlib import Path

        p = Path(path)
        plot_training(report, p.with_name(p.stem + "_training" + p.suffix))
        plt.close("all")
    recs = [r for r in report.records if "queries_per_s" in r]
    meshes = list(dict.fromkeys(r["mesh"] for r in recs))
    methods = list(dict.fromkeys(r["method"] for r in recs))
    fig, ax = plt.subplots(figsize=(7, 4))
    width = 0.8 / len(methods)
    for j, m in enumerate(methods):
        ys = [next((r["queries_per_s"] for r in recs if r["mesh"] == me and r["method"] == m),
                   np.nan) for me in meshes]
        ax.bar(np.arange(len(meshes)) + j * width, ys, width, label=m)
    ax.set_xticks(np.arange(len(meshes)) + 0.4 - width / 2)
    ax.set_xticklabels([f"{me}\n({next(r['triangles'] for r in recs if r['mesh'] == me)} tri)"
                        for me in meshes])
    ax.set_yscale("log")
    ax.set_xlabel("mesh (triangle count)")
    ax.set_ylabel("nearest-triangle queries per second [1/s]")
    ax.set_title("Nearest triangle: exact kd-tree query vs brute force vs trimesh")
    ax.legend(fontsize=8)
    ax.grid(True, axis="y", which="both", alpha=0.3)
    fig.tight_layout()
    if path:
        fig.savefig(path, dpi=120)
    return fig
