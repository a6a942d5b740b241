"""Chapter 7 benchmark: nearest-triangle queries per second (brute force vs the exact kd-tree
reference vs libigl's BVH vs trimesh, and NVIDIA Warp's BVH where installed), ground-truth
frame generation time, the fraction of ray samples that the 2.5 cm mesh-distance threshold
drops (:func:`run_nearest`); the avatar trainer's cost against the size of the sequence — time
to the first step, training samples/s, peak resident memory, queries/s — at 64², 128², 256²
and 40, 120, 300 frames, each in a fresh process (:func:`run_scale`); and held-out PSNR/SSIM
against CPU training time for the deformed avatar (expression fed to the mouth region,
everywhere, nowhere) and a static NeRF on the same frames (:func:`run_training`).

Speeds are reported as ratios measured in one run (``speedup`` = brute seconds / method
seconds on the same points). ``error`` is the largest distance difference from brute force
(metres; 0 means identical).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from nerf_edu.instrument import Report, Stopwatch, measure, record

COLUMNS = ["method", "mesh", "triangles", "queries", "seconds", "queries_per_s", "speedup",
           "error", "samples", "dropped", "step", "psnr", "ssim"]
SCALE_COLUMNS = ["method", "size", "frames", "first_step_seconds", "startup_seconds",
                 "steady_samples_per_second", "samples_per_second",
                 "geometry_seconds_per_frame", "peak_rss_mb", "base_rss_mb", "frames_mb",
                 "cache_mb", "queries_per_s", "eval_seconds_per_frame"]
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
    """Everything the chapter measures: :func:`run_nearest`, :func:`run_scale`, then
    :func:`run_training` (the deformed avatar with mouth conditioning and the static NeRF)."""
    report = run_nearest(fast)
    report.extend(run_scale(fast).records)
    report.extend(run_training(fast, variants=VARIANTS[:1] + VARIANTS[-1:]).records)
    return report


def _has_warp() -> bool:
    try:
        import warp  # noqa: F401
    except ImportError:
        return False
    return True


def run_nearest(fast: bool = False) -> Report:
    """Nearest-triangle queries/s and error against brute force — the kd-tree reference, the
    libigl BVH the trainer uses, Warp's BVH (where installed), trimesh — with each index's
    build time; ground-truth frame time; the fraction of samples the mesh distance drops."""
    import trimesh

    from nerf_edu.avatar.bvh import MeshBVH, WarpMeshBVH
    from nerf_edu.avatar.deform import INSTA_DISTANCE_THRESHOLD_M, drop_far_samples
    from nerf_edu.avatar.nearest import NearestTriangle, nearest_triangle_brute

    report = Report("avatar")
    rng = np.random.default_rng(0)
    n = 500 if fast else 4000
    for name, v, f in _meshes(fast):
        scale = float(np.linalg.norm(v.max(0) - v.min(0)))
        pts = v[rng.integers(0, len(v), n)] + rng.normal(scale=0.03 * scale, size=(n, 3))
        common = {"mesh": name, "triangles": len(f), "queries": n}
        n_brute = min(n, 300 if fast else 1000)
        t_brute = measure(nearest_triangle_brute, pts[:n_brute], v, f, repeats=1, warmup=0)
        brute_per_q = t_brute.min / n_brute
        ref = t_brute.value
        report.add(record("brute force", seconds=brute_per_q * n, error=0.0,
                          queries_per_s=1 / brute_per_q, speedup=1.0, measured_queries=n_brute,
                          **common))

        def add(method, build, query, extra, pts=pts, ref=ref, n_brute=n_brute,
                brute_per_q=brute_per_q, common=common):
            with Stopwatch() as sw:
                index = build()
            t = measure(query(index), pts, repeats=3 if fast else 5)
            dist = t.value.distance if hasattr(t.value, "distance") else t.value[1]
            report.add(record(method, seconds=t.min, build_seconds=sw.seconds,
                              error=float(np.abs(dist[:n_brute] - ref.distance).max()),
                              queries_per_s=len(pts) / t.min,
                              speedup=brute_per_q * len(pts) / t.min, **extra(index),
                              **common))

        add("kdtree+exact", lambda v=v, f=f: NearestTriangle(v, f), lambda ix: ix.query,
            lambda ix: {"tests_per_query": ix.last_tests / n})
        add("bvh (libigl AABB)", lambda v=v, f=f: MeshBVH(v, f), lambda ix: ix.query,
            lambda ix: {"build_mb": ix.nbytes / 2**20})
        if _has_warp():
            def warp_query(ix, pts=pts):
                ix.query(pts[:10])  # Warp compiles its kernel on first use
                return ix.query
            add("bvh (Warp, float32)", lambda v=v, f=f: WarpMeshBVH(v, f, device="cpu"),
                warp_query, lambda ix: {})
        mesh = trimesh.Trimesh(v, f, process=False)
        add("trimesh.proximity", lambda mesh=mesh: mesh,
            lambda m: (lambda p: trimesh.proximity.closest_point(m, p)), lambda ix: {})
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


#: Sequence sizes of :func:`run_scale`: (pixels, frames) grids, full and fast.
SCALE_SIZES, SCALE_FRAMES = (64, 128, 256), (40, 120, 300)
FAST_SIZES, FAST_FRAMES = (32, 48), (10, 30)


def scale_sequence(size: int, frames: int, n_test: int = 4) -> Path:
    """The built-in head sequence that :func:`run_scale` measures: ``frames`` frames at
    ``size``² px, the last ``n_test`` the test split, rendered once without supersampling
    (the cost of training on it does not depend on how its images were made) and cached."""
    from nerf_edu.avatar.scene import ensure_head_scene

    return Path(ensure_head_scene(size, frames, n_test=n_test, n_val=1, supersample=1))


def peak_rss_mb() -> float:
    """This process's peak resident memory in MiB: ``VmHWM`` of ``/proc/self/status`` (Linux;
    unlike ``getrusage``'s ``ru_maxrss`` it starts afresh when a process is started, rather than
    keeping the peak of the parent it was forked from), else ``ru_maxrss``."""
    try:
        for line in open("/proc/self/status"):
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    import resource
    import sys

    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 1024


def _scale_child(root: str, steps: int, options: dict, queue) -> None:
    """In a fresh process: train ``steps`` steps with the default config on ``root`` and
    report the clock at the first step, the rates and the peak resident memory."""
    import time

    try:
        from nerf_edu.avatar.config import AvatarConfig
        from nerf_edu.avatar.train import train_avatar

        base = peak_rss_mb()
        cfg = AvatarConfig(data=root, steps=steps, eval_every=steps, **options)
        called = time.time()
        result = train_avatar(cfg, show_progress=False)
        stats, final = result.data.train.stats, result.final
        queue.put({"first_step_at": called + result.first_step_seconds,
                   "startup_seconds": result.first_step_seconds,
                   "train_seconds": result.train_seconds,
                   "samples_per_second": final["samples_per_second"],
                   "steady_samples_per_second": stats["kept"] / max(
                       result.train_seconds - stats["geometry_seconds"], 1e-9),
                   "geometry_seconds_per_frame": stats["geometry_seconds"] / max(
                       stats["geometry_builds"], 1),
                   "kept": stats["kept"], "queries": stats["queries"],
                   "queries_per_s": stats["candidates"] / max(stats["march_seconds"], 1e-9),
                   "geometry_seconds": stats["geometry_seconds"],
                   "geometry_builds": stats["geometry_builds"],
                   "frames_read": result.data.train.frames.n_read,
                   "frames_mb": (result.data.train.frames.nbytes
                                 + result.data.test.frames.nbytes) / 2**20,
                   "cache_mb": (result.data.train.cached_bytes
                                + result.data.test.cached_bytes) / 2**20,
                   "read_seconds": result.data.train.frames.read_seconds,
                   "eval_seconds_per_frame": final["eval_seconds"] / final["frames"],
                   "psnr": final["psnr"], "base_rss_mb": base, "peak_rss_mb": peak_rss_mb()})
    except BaseException as err:  # noqa: BLE001 - reported to the parent, which raises
        queue.put({"error": f"{type(err).__name__}: {err}"})


def measure_sequence(root: str | Path, steps: int, timeout: float = 1800.0,
                     **options) -> dict:
    """Train ``steps`` steps on the INSTA folder ``root`` in a fresh process (so that peak
    memory is this run's alone) and return what :func:`_scale_child` measured, with
    ``first_step_seconds`` counted from the process's start (interpreter and imports
    included)."""
    import multiprocessing
    import queue as queues
    import time

    ctx = multiprocessing.get_context("spawn")
    results = ctx.Queue()
    started = time.time()
    proc = ctx.Process(target=_scale_child, args=(str(root), steps, options, results))
    proc.start()
    out = None
    try:
        while out is None and time.time() - started < timeout:
            try:
                out = results.get(timeout=1.0)
            except queues.Empty:
                if not proc.is_alive():  # died without a word (killed, or out of memory)
                    break
    finally:
        proc.join(timeout=60)
        if proc.is_alive():
            proc.kill()
    if out is None:
        raise RuntimeError(f"measure_sequence({root}): the measuring process ended without a "
                           f"result (exit code {proc.exitcode}); in a script, start the "
                           "benchmark under `if __name__ == '__main__':` (multiprocessing)")
    if "error" in out:
        raise RuntimeError(f"measure_sequence({root}): {out['error']}")
    out["first_step_seconds"] = out.pop("first_step_at") - started
    out["seconds_per_step"] = out["train_seconds"] / steps
    return out


def run_scale(fast: bool = False, *, sizes=None, frames=None, steps: int | None = None,
              **options) -> Report:
    """Cost against the size of the sequence: for each image size and number of frames, a
    fresh process trains ``steps`` steps (default 30; fast 5) with the default config and
    reports the seconds to its first step (from the process's start, and from the call of
    the trainer), training samples/s (kept samples per second of training: all of it, and
    without the one-off building of each frame's tree and band, which a frame pays once while
    the cache holds it), seconds per step, peak and start-up resident memory, and the
    nearest-triangle queries/s of the marching.

    Nothing is prepared per frame before the first step, so the time to the first step and
    the memory do not grow with the number of frames; the frames a run has read stay in
    memory as uint8 images and float32 meshes, their trees and voxel bands in a bounded cache.
    """
    sizes = sizes or (FAST_SIZES if fast else SCALE_SIZES)
    frames = frames or (FAST_FRAMES if fast else SCALE_FRAMES)
    steps = steps or (5 if fast else 30)
    report = Report("avatar-scale")
    for size in sizes:
        for n in frames:
            root = scale_sequence(size, n)
            out = measure_sequence(root, steps, **options)
            report.add(record("avatar trainer", seconds=out["train_seconds"], size=size,
                              frames=n, steps=steps, **{k: v for k, v in out.items()
                                                          if k != "train_seconds"}))
    report.notes.append("first_step_seconds: from the start of a fresh process (interpreter "
                        "and imports included) to the first training step; startup_seconds: "
                        "from the call of train_avatar; peak_rss_mb: the process's peak "
                        "resident memory (base_rss_mb: after imports; frames_mb: what the "
                        "frames read hold, uint8 images and float32 meshes; cache_mb: the "
                        "trees and bands kept, at most cache_mb of the config); a background "
                        "thread reads every frame while the run trains")
    return report


def plot_scale(report: Report, path=None):
    """Time to the first step, training samples/s and peak memory against the number of
    frames, one line per image size."""
    import matplotlib.pyplot as plt

    recs = [r for r in report.records if "first_step_seconds" in r and "frames" in r]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for size in sorted({r["size"] for r in recs}):
        rs = sorted((r for r in recs if r["size"] == size), key=lambda r: r["frames"])
        x = [r["frames"] for r in rs]
        axes[0].plot(x, [r["first_step_seconds"] for r in rs], "o-", label=f"{size}² px")
        axes[1].plot(x, [r["steady_samples_per_second"] for r in rs], "o-",
                     label=f"{size}² px")
        line, = axes[2].plot(x, [r["peak_rss_mb"] for r in rs], "o-", label=f"{size}² px")
        axes[2].plot(x, [r["peak_rss_mb"] - r.get("frames_mb", 0) - r.get("cache_mb", 0)
                         for r in rs], "s--", color=line.get_color(), alpha=0.6,
                     label=f"{size}² px, less frames and cache")
    for ax, label in zip(axes, ("time to the first step [s]",
                                "training samples/s, builds excluded [1/s]",
                                "peak resident memory [MiB]"), strict=True):
        ax.set_xlabel("frames in the sequence [count]")
        ax.set_ylabel(label)
        ax.set_ylim(bottom=0)
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize=8)
    axes[2].legend(fontsize=7)
    fig.suptitle("Avatar trainer: cost against the size of the sequence (fresh process each)")
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    if path:
        fig.savefig(path, dpi=120)
    return fig


def run_training(fast: bool = False, *, variants=VARIANTS, data: str | None = None,
                 scene: str = "built-in head", size: int | None = None, steps: int | None = None,
                 show_progress: bool = False, results: list | None = None,
                 **overrides) -> Report:
    """Train each of ``variants`` ((label, model, expression) triples) on the same frames
    and record test PSNR/SSIM against training seconds at every evaluation.

    ``data``: an INSTA folder (default: the built-in head); ``size``/``steps`` default to
    48 px / 300 steps (fast) or the main job's 128 px / 1000 steps. Records: method, scene,
    step, seconds (training steps only: frames are read and their trees built inside the
    steps that first draw them), psnr, ssim, samples (kept, per step), samples_per_second,
    dropped_fraction, params, steps. ``results``: a list that receives each variant's
    :class:`~nerf_edu.avatar.train.AvatarResult`; the variants share one read of the frames."""
    from nerf_edu.avatar.config import AvatarConfig
    from nerf_edu.avatar.train import train_avatar

    size = size or (48 if fast else 128)
    steps = steps or (300 if fast else 1000)
    report = Report("avatar-train")
    shared = None
    for label, model, expression in variants:
        cfg = AvatarConfig(data=data, scene_size=size, model=model, expression=expression,
                           steps=steps, eval_every=max(steps // 6, 1), **overrides)
        result = train_avatar(cfg, data=shared, show_progress=show_progress)
        shared = result.data  # the same frames, read once, for every variant
        if results is not None:
            results.append(result)
        n_params = result.field.n_params()
        for rec in result.history:
            report.add({**rec, "method": label, "scene": scene, "params": n_params,
                        "steps": steps, "size": size})
    report.notes.append("PSNR/SSIM: mean over the test frames (novel expressions and poses), "
                        "full images over white; seconds = training steps only (reading a "
                        "frame and building its tree happen in the first step that draws it)")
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

    if path:
        p = Path(path)
        if any(r.get("method") not in ("avatar trainer",) and "psnr" in r
               for r in report.records):
            plot_training(Report("avatar-train", [r for r in report.records
                                                  if r.get("method") != "avatar trainer"]),
                          p.with_name(p.stem + "_training" + p.suffix))
        if any(r.get("method") == "avatar trainer" for r in report.records):
            plot_scale(report, p.with_name(p.stem + "_scale" + p.suffix))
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
