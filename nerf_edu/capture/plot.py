"""The figure ``nerf-edu poses`` writes (``cameras.png``): every registered camera as a
frustum around the sparse points, in the dataset's frame (z up, cameras ~4 units from the
centre), training and held-out views in different colours."""

from __future__ import annotations

import numpy as np

__all__ = ["frustum_lines", "plot_cameras"]

#: How many sparse points the figure draws at most (a random subset, seeded).
MAX_POINTS = 4000


def frustum_lines(c2w: np.ndarray, camera: dict, depth: float) -> np.ndarray:
    """(8, 2, 3) segments of the pyramid of a camera (OpenGL camera-to-world ``c2w``, 4x4)
    with the field of view of ``camera`` (transforms.json keys fl_x fl_y w h), ``depth``
    units deep: four edges from the centre and the four sides of the image rectangle."""
    hx = 0.5 * camera["w"] / camera["fl_x"] * depth
    hy = 0.5 * camera["h"] / camera["fl_y"] * depth
    corners_cam = np.array([[-hx, -hy, -depth], [hx, -hy, -depth], [hx, hy, -depth],
                            [-hx, hy, -depth]])
    corners = corners_cam @ c2w[:3, :3].T + c2w[:3, 3]
    centre = c2w[:3, 3]
    edges = [(centre, c) for c in corners]
    edges += [(corners[i], corners[(i + 1) % 4]) for i in range(4)]
    return np.array(edges)


def plot_cameras(c2w: np.ndarray, points: np.ndarray | None, colors: np.ndarray | None,
                 camera: dict, splits: dict[str, list[int]] | None = None,
                 title: str | None = None, seed: int = 0):
    """A matplotlib 3D figure of the camera frusta (``c2w``: (N, 4, 4) OpenGL camera-to-world)
    around the sparse ``points`` (P, 3) in their ``colors`` (P, 3) uint8; ``splits``: frame
    indices of train / val / test, drawn in three colours. The view is clipped to the cameras
    and 95 % of the points (far outliers left out)."""
    import matplotlib.pyplot as plt

    c2w = np.asarray(c2w, dtype=np.float64)
    centres = c2w[:, :3, 3]
    fig = plt.figure(figsize=(7.5, 6.5))
    ax = fig.add_subplot(projection="3d")
    extent = np.abs(centres).max() if len(centres) else 1.0
    if points is not None and len(points):
        points = np.asarray(points, dtype=np.float64)
        reach = np.abs(points).max(axis=1)
        limit = max(extent, float(np.quantile(reach, 0.95)))
        keep = np.flatnonzero(reach <= limit)
        rng = np.random.default_rng(seed)
        if len(keep) > MAX_POINTS:
            keep = rng.choice(keep, MAX_POINTS, replace=False)
        c = None if colors is None else np.asarray(colors)[keep] / 255.0
        ax.scatter(*points[keep].T, s=1.0, c=c, alpha=0.6, depthshade=False,
                   label=f"sparse points ({len(keep)} of {len(points)} drawn)")
    else:
        limit = extent
    depth = 0.12 * max(float(np.linalg.norm(centres, axis=1).mean()), 1e-6)
    style = {"train": ("tab:blue", "training views"), "val": ("tab:orange", "validation views"),
             "test": ("tab:red", "test views")}
    groups = splits or {"train": list(range(len(c2w)))}
    for name, idx in groups.items():
        color, label = style.get(name, ("tab:gray", name))
        for k, i in enumerate(idx):
            for e, (a, b) in enumerate(frustum_lines(c2w[i], camera, depth)):
                first = k == 0 and e == 0
                ax.plot(*np.stack([a, b]).T, color=color, lw=0.8,
                        label=f"{label} ({len(idx)})" if first else None)
    ax.scatter([0], [0], [0], marker="+", color="k", s=60, label="centre (origin)")
    lim = 1.05 * limit
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_zlim(-lim, lim)
    ax.set_box_aspect((1, 1, 1))
    ax.set_xlabel("x [scene units]")
    ax.set_ylabel("y [scene units]")
    ax.set_zlabel("z (up) [scene units]")
    ax.set_title(title or "camera poses", fontsize=9)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    return fig
