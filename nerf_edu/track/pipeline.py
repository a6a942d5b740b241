"""``nerf-edu track VIDEO --out DIR``: from a video to a folder the avatar trainer reads.

The stages, each with its progress bar:

1. **landmarks** — the face's 478 mediapipe landmarks in every frame
   (:func:`~nerf_edu.track.landmarks.track_landmarks`); frames without the face are skipped,
   up to a limit;
2. **crop** — one steady square around the head for the whole sequence, resized to ``size``
   (:func:`~nerf_edu.track.crop.steady_crop`): a fixed virtual camera;
3. **fit** — the ICT face model to the landmarks: focal length, a pose per frame, one identity,
   expressions per frame (:func:`~nerf_edu.track.fit.fit_sequence`), through the landmarks'
   places on the model (:func:`~nerf_edu.track.correspond.landmark_embedding`, computed once
   per model and cached);
4. **write** — per frame the cropped image with its matte as alpha
   (:mod:`nerf_edu.track.matte`), the tracked mesh, its depth and region labels rendered from
   the camera, the expression weights; then the transforms with intrinsics (the test split is
   the last frames, as INSTA's is), ``canonical.obj`` (the identity at a neutral expression),
   ``track.json`` (what was found and how well: the landmark reprojection error of every frame)
   and ``track.png`` (a plot of it).

The folder is written under a temporary name beside ``DIR`` and renamed when complete, so a
crash or Ctrl-C leaves no half-written dataset, and ``DIR`` must not already hold files: nothing
that is there is ever overwritten. The avatar trainer never imports this package: it reads INSTA
folders, whoever wrote them.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from nerf_edu.avatar.head import EXPRESSION_NAMES
from nerf_edu.track.video import TrackError, open_frames

__all__ = ["AVATAR_EXPRESSIONS", "OUTPUT_REGIONS", "TrackResult", "find_ict_model", "output_mesh",
           "parse_test_frames", "track_video"]

#: The tracked mesh written for the avatar: the closed head (the inner mouth and the eye helper
#: meshes are open surfaces).
OUTPUT_REGIONS = ("face", "head_neck", "eyeball_left", "eyeball_right")
#: The coefficients the avatar reads (the first 16 of each expression file), in this order —
#: the built-in heads' names. The model's other expressions follow them in the file.
AVATAR_EXPRESSIONS = EXPRESSION_NAMES
#: Where hair may stand beyond the mesh and still be matted in, metres.
HAIR_REACH_M = 0.02
#: The neck is cut this far below the chin (the model's landmark 8), metres: below it is torso,
#: which the head model does not follow (it stays put while the head turns).
NECK_CUT_M = 0.04


def find_ict_model(path: str | os.PathLike | None) -> Path:
    """The ICT face model to use: ``path``, else ``$NERF_EDU_ICT``, else
    ``../shared/data/ict_face/ict_face_full.npz`` beside the working folder or the project;
    a :class:`TrackError` saying how to get it when there is none."""
    if path is not None:
        return Path(path)
    if os.environ.get("NERF_EDU_ICT"):
        return Path(os.environ["NERF_EDU_ICT"])
    rel = Path("shared") / "data" / "ict_face" / "ict_face_full.npz"
    for base in (Path.cwd().parent, Path(__file__).resolve().parents[2].parent):
        if (base / rel).is_file():
            return base / rel
    raise TrackError("no ICT face model given: pass --ict PATH, the FaceXModel folder of "
                     "ICT-FaceKit (git clone https://github.com/ICT-VGL/ICT-FaceKit, MIT) or a "
                     "packed ict_face_full.npz, or set NERF_EDU_ICT")


def parse_test_frames(value: str | float | int, n_frames: int) -> int:
    """How many of ``n_frames`` frames are the test split: ``"15%"`` or ``0.15`` (a fraction)
    or ``40`` (a count); at least 1, and at least 2 frames must remain for training.

    >>> parse_test_frames("15%", 400), parse_test_frames(0.1, 30), parse_test_frames("7", 30)
    (60, 3, 7)
    """
    text = str(value).strip()
    try:
        if text.endswith("%"):
            count = round(float(text[:-1]) / 100 * n_frames)
        elif "." in text or float(text) < 1:
            count = round(float(text) * n_frames)
        else:
            count = int(text)
    except ValueError:
        raise TrackError(f"--test-frames: '{value}' is not a count, a fraction or a "
                         f"percentage; use e.g. 15% or 0.15 or 40") from None
    count = max(1, count)
    if count > n_frames - 2:
        raise TrackError(f"--test-frames: {count} test frames leave fewer than 2 of the "
                         f"{n_frames} tracked frames for training; use fewer")
    return count


@dataclass
class TrackResult:
    """What :func:`track_video` wrote: the folder ``root``, the frames kept and their
    split, the focal length (output pixels), the median landmark reprojection error (pixels,
    all landmarks of all frames), the seconds of each stage and the tracker's notes."""

    root: Path
    frames: int
    test_frames: int
    skipped: int
    focal: float
    median_error_px: float
    seconds: dict = field(default_factory=dict)
    notes: list = field(default_factory=list)


def _check_out(out: Path) -> None:
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise TrackError(f"{out}: already exists and is not an empty folder; nothing in it is "
                         f"overwritten: choose another --out or remove it")


def _expression_order(names: tuple[str, ...]) -> np.ndarray:
    """Model expression indices in file order: :data:`AVATAR_EXPRESSIONS` first (those the
    model has), then the rest in the model's order."""
    first = [names.index(n) for n in AVATAR_EXPRESSIONS if n in names]
    return np.array(first + [i for i in range(len(names)) if i not in first], dtype=np.int64)


def track_video(
    source: str | os.PathLike,
    out: str | os.PathLike,
    *,
    size: int = 512,
    ict: str | os.PathLike | None = None,
    focal: float | None = None,
    test_frames: str | float | int = "15%",
    max_missing: float | int = 0.1,
    min_frames: int = 10,
    fit=None,
    refine=True,
    hair_reach: float = HAIR_REACH_M,
    show_progress: bool = True,
    log=print,
) -> TrackResult:
    """Track the face in ``source`` (a video file or a folder of frames) and write the INSTA
    folder ``out`` (see the module docstring). ``size``: output pixels per side; ``ict``: the
    model (:func:`find_ict_model`); ``focal``: the camera's focal length in pixels of the
    original frames (None: estimated); ``test_frames``: :func:`parse_test_frames`;
    ``max_missing``: frames without a face that may be skipped (a count, or a fraction of
    the frames); ``fit``: a :class:`~nerf_edu.track.fit.FitConfig` to start from; ``refine``:
    the photometric refinement (:mod:`nerf_edu.track.refine`): True, a
    :class:`~nerf_edu.track.refine.RefineConfig`, or False to leave the landmark fit as it
    is; ``hair_reach``: how far (metres) beside the mesh's silhouette the matte keeps hair."""
    from nerf_edu.avatar.ict import read_ict_model
    from nerf_edu.avatar.insta import frame_name
    from nerf_edu.instrument import Stopwatch, progress
    from nerf_edu.track.correspond import landmark_embedding
    from nerf_edu.track.crop import steady_crop
    from nerf_edu.track.fit import FitConfig, LandmarkModel, fit_sequence
    from nerf_edu.track.landmarks import track_landmarks
    from nerf_edu.track.matte import PersonSegmenter, refine_matte
    from nerf_edu.track.refine import RefineConfig

    out = Path(out)
    if isinstance(size, bool) or not isinstance(size, int) or not 32 <= size <= 4096:
        raise TrackError(f"--size: must be a whole number of pixels in 32..4096, got {size!r}; "
                         f"use 256 (CPU) or 512")
    if focal is not None and not (math.isfinite(focal) and focal > 0):
        raise TrackError(f"--focal: must be a positive number of pixels, got {focal!r}")
    _check_out(out)
    model_path = find_ict_model(ict)
    model = read_ict_model(model_path)
    if model.n_identities == 0 or model.landmarks68 is None:
        raise TrackError(f"{model_path}: has no identity shapes or no landmarks_multipie68: the "
                         f"tracker fits the full ICT model; give ict_face_full.npz or the "
                         f"FaceXModel folder")
    frames = open_frames(source, min_frames=min_frames)
    seconds: dict[str, float] = {}
    bar = {"disable": not show_progress}

    # 1. landmarks
    with Stopwatch() as sw:
        track = track_landmarks(
            frames, name=frames.frame_name, max_missing=max_missing, n_frames=len(frames),
            progress=lambda it: progress(it, total=len(frames), desc="landmarks", **bar))
    seconds["landmarks"] = sw.seconds
    if len(track) < min_frames:
        raise TrackError(f"{frames.path}: a face in {len(track)} frames, the tracker needs at "
                         f"least {min_frames}; give a longer video")
    n_test = parse_test_frames(test_frames, len(track))

    # 2. crop, 3. fit
    crop = steady_crop(track.points, track.width, track.height, size)
    points = crop.to_output(track.points)
    centre = crop.principal_point(track.width, track.height)
    with Stopwatch() as sw:
        embedding = landmark_embedding(
            model, progress=lambda it: progress(it, desc="placing landmarks on the model",
                                                **bar))
    seconds["landmark_places"] = sw.seconds
    config = dataclasses.replace(fit) if fit is not None else FitConfig()  # the caller's stays
    config.focal = None if focal is None else focal * crop.scale
    config.focal_prior = config.focal_prior or _focal_prior(track, crop)
    landmark_model = LandmarkModel.from_embedding(model, embedding)
    with Stopwatch() as sw:
        result = fit_sequence(landmark_model, points, centre, config,
                              progress=lambda it: progress(it, desc="fitting", **bar))
    seconds["fit"] = sw.seconds
    log(f"fit: {len(track)} frames, focal {result.focal:.1f} px at {size} px, landmark "
        f"reprojection error median {np.median(result.error):.2f} px, 90% "
        f"{np.percentile(result.error, 90):.2f} px")

    # 4. the frames: crops and the person's matte, kept for the refinement and the writing
    position = {int(f): k for k, f in enumerate(track.frames)}
    images = np.zeros((len(track), size, size, 3), np.uint8)
    persons = np.zeros((len(track), size, size), np.uint8)
    segmenter = PersonSegmenter()
    try:
        with Stopwatch() as sw:
            for index, rgb in progress(frames, total=len(frames), desc="matting", **bar):
                k = position.get(index)
                if k is None:
                    continue
                image, valid = crop.apply(rgb)
                images[k] = image
                persons[k] = np.round(refine_matte(segmenter(image), image) * valid * 255)
        seconds["matte"] = sw.seconds
    finally:
        segmenter.close()

    # 5. photometric refinement of poses and expressions
    used, triangles, triangle_ids = output_mesh(model)
    region_of = model.triangle_region[triangle_ids]
    refine_history: list[dict] = []
    if refine is not None and refine is not False:
        with Stopwatch() as sw:
            result, refine_history = _refine(model, landmark_model, result, points, images,
                                             persons, used, triangles, region_of, config,
                                             RefineConfig() if refine is True else refine,
                                             progress=lambda it: progress(
                                                 it, desc="refining (photometric)", **bar))
        seconds["refine"] = sw.seconds
        log(f"refined: texture residual {refine_history[-1]['residual']:.4f}, landmark error "
            f"median {np.median(result.error):.2f} px")
    error = result.error

    # 6. write
    with Stopwatch() as sw:
        entries, stats = write_tracked(
            out, model, result, images, persons, track.frames, n_test, hair_reach=hair_reach,
            report=lambda names, stats: _report(frames, track, crop, result, size, n_test,
                                                names, stats, seconds, model_path, embedding,
                                                frame_name, refine_history),
            progress=lambda it: progress(it, desc="writing frames", **bar))
    seconds["write"] = sw.seconds
    n_triangles = len(output_mesh(model)[1])
    for note in track.notes:
        log(f"note: {note}")
    log(f"{out}: {len(entries)} frames ({len(entries) - n_test} train, {n_test} test), "
        f"{size}x{size} px, {n_triangles} triangles; torso removed from "
        f"{100 * np.mean(stats['removed']):.1f}% of the person's matte")
    return TrackResult(out, len(entries), n_test, len(track.missing), result.focal,
                       float(np.median(error)), seconds, track.notes)


def write_tracked(out: Path, model, result, images: np.ndarray, persons: np.ndarray,
                  frame_ids, n_test: int, *, hair_reach: float = HAIR_REACH_M,
                  skin: bool = True, report=None, progress=None) -> tuple[list[dict], dict]:
    """Write the INSTA folder ``out`` of a finished fit ``result`` (a
    :class:`~nerf_edu.track.fit.FitResult` at the frames' pixel scale) of the frames
    ``images`` (T, S, S, 3) uint8 with the person's matte ``persons`` (T, S, S) uint8 (video
    frame numbers ``frame_ids``). Per frame: the image with the head's matte as alpha
    (:func:`~nerf_edu.track.matte.head_matte`; with ``skin``, below the chin only what has
    the colour of the face's skin, :class:`~nerf_edu.track.matte.SkinModel`), the mesh
    (:func:`output_mesh`), its depth and region labels, the expressions. Then the transforms
    (the last ``n_test`` frames are the test split), ``canonical.obj``, and ``track.json``
    (``report(names, stats)``, when given) with its plot. Written under a temporary name
    beside ``out`` and renamed when complete. Returns the frame entries and the matte's
    statistics."""
    import cv2

    from nerf_edu.avatar.groundtruth import render_mesh
    from nerf_edu.avatar.insta import write_frame_files, write_obj, write_transforms
    from nerf_edu.render.rays import Intrinsics
    from nerf_edu.track.matte import SkinModel, head_matte

    size = images.shape[1]
    used, triangles, triangle_ids = output_mesh(model)
    region_of = model.triangle_region[triangle_ids]
    chin = model.vertices[model.landmarks68[8], 1]
    above_chin = (model.vertices[used][triangles][..., 1] > chin).any(1)
    identity_shape = model.shape(result.identity)[used]
    deltas = model.expression_deltas[:, used].astype(np.float64)
    order = _expression_order(model.expression_names)
    names = [model.expression_names[i] for i in order]
    header = (f"ICT expression weights in [0, 1], in this order: {' '.join(names)} "
              f"(nerf-edu's avatar reads the first {len(AVATAR_EXPRESSIONS)})")
    flip = np.diag([1.0, -1.0, -1.0])  # OpenCV camera axes -> OpenGL (INSTA's)
    cam_centre = -np.median(result.translation @ flip, axis=0)  # the head near the origin
    c2w = np.eye(4)
    c2w[:3, 3] = cam_centre
    intrinsics = Intrinsics(fx=result.focal, fy=result.focal, cx=float(result.centre[0]),
                            cy=float(result.centre[1]), w=size, h=size)
    entries, stats = [], {"alpha": [], "removed": []}

    def view_of(k: int):
        shape = identity_shape + np.tensordot(result.expression[k], deltas, axes=1)
        camera = shape @ result.rotation[k].T + result.translation[k]
        world = camera @ flip + cam_centre
        return camera, world, render_mesh(world, triangles, np.ones_like(world), intrinsics,
                                          c2w, supersample=1)

    skin_model = None
    if skin:  # the skin's colour, from the face under the mesh in a dozen frames
        face_region = model.region_names.index("face")
        pixels = []
        for k in np.linspace(0, len(images) - 1, min(12, len(images))).astype(int):
            tri = view_of(k)[2].triangle
            on_face = (tri >= 0) & (region_of[np.maximum(tri, 0)] == face_region) & \
                (persons[k] > 200)
            on_face = cv2.erode(on_face.astype(np.uint8), np.ones((5, 5))) > 0
            pixels.append(images[k][on_face])
        skin_model = SkinModel(np.concatenate(pixels))
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    frames = range(len(images)) if progress is None else progress(range(len(images)))
    try:
        write_obj(tmp / "canonical.obj", identity_shape, triangles)
        for k in frames:
            camera, world, view = view_of(k)
            hit = view.triangle >= 0
            head = hit & above_chin[np.maximum(view.triangle, 0)]
            person = persons[k].astype(np.float32) / 255
            depth = float(np.median(camera[:, 2]))
            alpha, removed = head_matte(
                person, hit, hair_reach * result.focal / depth, head=head,
                skin=None if skin_model is None else skin_model.probability(images[k]))
            labels = np.where(hit, region_of[np.maximum(view.triangle, 0)] + 1, 0)
            labels = np.where((labels == 0) & (alpha > 0.5), 250, labels)
            labels = np.where(removed > 0.5, 255, labels).astype(np.uint8)
            rgba = np.concatenate([images[k] / 255.0, alpha[..., None]], -1)
            entries.append(write_frame_files(
                tmp, int(frame_ids[k]), rgba=rgba, depth=view.depth, seg=labels, vertices=world,
                triangles=triangles, expression=result.expression[k][order],
                expression_header=header))
            stats["alpha"].append(float(alpha.mean()))
            stats["removed"].append(float(removed.sum() / max(person.sum(), 1e-9)))
        write_transforms(tmp, intrinsics, entries, np.repeat(c2w[None], len(entries), 0),
                         n_test=n_test, n_val=min(5, n_test))
        if report is not None:
            info = report(names, stats)
            (tmp / "track.json").write_text(json.dumps(info, indent=1))
            _plot(info, tmp / "track.png")
        if out.exists():
            out.rmdir()  # empty (checked before anything was computed)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return entries, stats


def output_mesh(model, regions=OUTPUT_REGIONS, neck_cut: float = NECK_CUT_M):
    """``(vertex_ids, triangles, triangle_ids)`` of the mesh written for the avatar: the
    triangles of ``regions`` above a horizontal cut ``neck_cut`` metres below the chin in the
    neutral mesh (:meth:`~nerf_edu.avatar.ict.ICTModel.submesh`, then cut)."""
    used, triangles, triangle_ids = model.submesh(regions)
    y_cut = model.vertices[model.landmarks68[8], 1] - neck_cut
    keep = (model.vertices[used][triangles][..., 1] >= y_cut).all(1)
    ids = triangle_ids[keep]
    mask = np.zeros(len(model.triangles), dtype=bool)
    mask[ids] = True
    tri = model.triangles[ids]
    used = np.unique(tri)
    remap = np.full(len(model.vertices), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return used, remap[tri], ids


def _focal_prior(track, crop) -> float:
    """The prior focal length (output pixels): a 50° horizontal field of view across the
    original frame's width (a typical phone or webcam lens)."""
    return 0.5 * track.width / math.tan(math.radians(25.0)) * crop.scale


def _refine(model, landmark_model, result, points, images, persons, used, triangles,
            region_of, config, cfg, progress):
    """The photometric refinement (:func:`~nerf_edu.track.refine.refine_poses`) of the fit
    ``result`` on the frames ``images`` / ``persons`` (uint8), at most ``cfg.max_size`` px: the
    surface points are vertices of the written mesh on the face and the head (not the
    eyeballs, whose gaze the expressions do not hold). Returns the refined result (its
    residual recomputed) and the refinement's records."""
    import cv2

    from nerf_edu.avatar.groundtruth import vertex_normals
    from nerf_edu.track.fit import FitResult, project
    from nerf_edu.track.refine import refine_poses, surface_model, surface_points

    size = images.shape[1]
    work = min(size, cfg.max_size)
    s = work / size
    if s < 1:
        images = np.stack([cv2.resize(im, (work, work), interpolation=cv2.INTER_AREA)
                           for im in images])
        persons = np.stack([cv2.resize(p, (work, work), interpolation=cv2.INTER_AREA)
                            for p in persons])
    identity_shape = model.shape(result.identity)[used]
    names = model.region_names
    vertex_region = np.full(len(used), -1)
    for k in range(3):
        vertex_region[triangles[:, k]] = region_of
    keep = np.isin(vertex_region, [names.index(r) for r in ("face", "head_neck")])
    local = surface_points(identity_shape, triangles, keep)
    surface = surface_model(model, used[local])
    normals = vertex_normals(identity_shape, triangles)[local]
    state = {"R": result.rotation, "T": result.translation, "focal": result.focal * s,
             "identity": result.identity, "expression": result.expression,
             "centre": result.centre * s}
    weights = np.broadcast_to(landmark_model.weights, points.shape[:2]).copy()
    state, history = refine_poses(images.astype(np.float32) / 255,
                                  persons.astype(np.float32) / 255, landmark_model,
                                  points * s, weights, state, surface, normals, config, cfg,
                                  progress=progress)
    x = landmark_model.points(state["identity"], state["expression"])
    X = np.einsum("tij,tlj->tli", state["R"], x) + state["T"][:, None]
    residual = points - project(X, result.focal, result.centre)
    return FitResult(result.focal, result.centre, state["R"], state["T"], state["identity"],
                     state["expression"], residual, result.history), history


def _report(frames, track, crop, result, size, n_test, names, stats, seconds, model_path,
            embedding, frame_name, refine_history=()) -> dict:
    err = result.error
    per_frame = np.median(err, axis=1)
    return {
        "generator": "nerf-edu track", "created": time.strftime("%Y-%m-%d %H:%M:%S"),
        "source": str(frames.path), "source_frames": len(frames), "fps": frames.fps,
        "source_size": [track.width, track.height], "size": size,
        "crop": {"x0": crop.x0, "y0": crop.y0, "side": crop.side},
        "model": str(model_path), "landmarks": int(err.shape[1]),
        "landmark_calibration_views": embedding.views,
        "frames": [frame_name(int(f)) for f in track.frames],
        "skipped": [int(f) for f in track.missing], "test_frames": n_test,
        "focal_px": result.focal, "principal_point_px": [float(c) for c in result.centre],
        "expression_names": names, "avatar_reads": len(AVATAR_EXPRESSIONS),
        "identity": [float(b) for b in result.identity],
        "reprojection_px": {
            "median": float(np.median(err)), "mean": float(err.mean()),
            "p90": float(np.percentile(err, 90)),
            "weighted_rms": float(np.sqrt((embedding.weights()[None] * err**2).sum()
                                          / (len(err) * embedding.weights().sum()))),
            "per_frame_median": [float(x) for x in per_frame],
            "per_frame_p90": [float(x) for x in np.percentile(err, 90, axis=1)],
        },
        "matte": {"mean_alpha": float(np.mean(stats["alpha"])),
                  "torso_fraction_of_person": float(np.mean(stats["removed"]))},
        "seg_labels": {"0": "background", "1..": "mesh region + 1 (face, head_neck, eyeballs)",
                       "250": "matted in, off the mesh (hair)", "255": "removed as torso"},
        "fit_history": result.history, "refine_history": list(refine_history),
        "seconds": seconds, "notes": track.notes,
    }


def _plot(info: dict, path: Path) -> None:
    from matplotlib.figure import Figure  # no pyplot: a notebook's backend stays as it is

    med = np.array(info["reprojection_px"]["per_frame_median"])
    p90 = np.array(info["reprojection_px"]["per_frame_p90"])
    x = np.arange(len(med))
    fig = Figure(figsize=(7, 3))
    ax = fig.subplots()
    ax.plot(x, p90, lw=0.8, label="90th percentile")
    ax.plot(x, med, lw=1.2, label="median")
    ax.axvspan(len(med) - info["test_frames"] - 0.5, len(med) - 0.5, color="0.9",
               label="test frames")
    ax.set_xlabel("tracked frame [index]")
    ax.set_ylabel(f"landmark error [px at {info['size']}²]")
    ax.set_title(f"landmark reprojection error, median {info['reprojection_px']['median']:.2f} px")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
