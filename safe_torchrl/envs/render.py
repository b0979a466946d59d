"""Drawing one scene (drones, trails, targets, obstacles) to an RGB array with matplotlib."""

from __future__ import annotations

from typing import Optional

import numpy as np

__all__ = ["render_scene"]


def render_scene(
    trail: np.ndarray,
    target: np.ndarray,
    obstacle_position: np.ndarray,
    obstacle_radius: np.ndarray,
    drone_radius: float,
    world_size: float,
    safety_margin: float = 0.0,
    title: Optional[str] = None,
    size_px: int = 480,
    buildings: Optional[np.ndarray] = None,
) -> np.ndarray:
    """Render a 2-D or 3-D scene; returns an [H, W, 3] uint8 image.

    Args:
        trail: positions so far [T, N, d] (the last row is the current position).
        target: [N, d]; obstacle_position: [M, d]; obstacle_radius: [M].
        safety_margin: drawn as a dashed ring around each obstacle (the barrier's keep-out zone).
        buildings: [K, 2, d] each building's low and high corners (None: none).
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    trail = np.asarray(trail)
    n, d = trail.shape[1], trail.shape[2]
    dpi = 96
    fig = Figure(figsize=(size_px / dpi, size_px / dpi), dpi=dpi)
    canvas = FigureCanvasAgg(fig)
    colors = [f"C{i % 10}" for i in range(n)]
    if d == 2:
        ax = fig.add_subplot(1, 1, 1)
        for low, high in (() if buildings is None else buildings):
            from matplotlib.patches import Rectangle

            ax.add_patch(Rectangle(low, *(high - low), color="0.55"))
        for k in range(len(obstacle_radius)):
            c = obstacle_position[k]
            ax.add_patch(_circle(c, obstacle_radius[k], color="0.55"))
            if safety_margin > 0:
                ax.add_patch(_circle(c, obstacle_radius[k] + drone_radius + safety_margin, fill=False, ls="--", color="0.4"))
        for i in range(n):
            ax.plot(trail[:, i, 0], trail[:, i, 1], color=colors[i], lw=1.2)
            ax.add_patch(_circle(trail[-1, i], drone_radius, color=colors[i], alpha=0.6))
            ax.plot(*target[i], marker="*", color=colors[i], mec="k", mew=0.5, ms=11)
            ax.annotate(str(i + 1), trail[-1, i], ha="center", va="center", fontsize=8)
        ax.set_xlim(0, world_size)
        ax.set_ylim(0, world_size)
        ax.set_aspect("equal")
        ax.set_xlabel("x (km)")
        ax.set_ylabel("y (km)")
    else:
        ax = fig.add_subplot(1, 1, 1, projection="3d")
        u, v = np.mgrid[0 : 2 * np.pi : 16j, 0 : np.pi : 8j]
        for low, high in (() if buildings is None else buildings):
            ax.bar3d(*low, *(high - low), color="0.55", alpha=0.3, shade=False)
        for k in range(len(obstacle_radius)):
            c, r = obstacle_position[k], obstacle_radius[k]
            ax.plot_surface(c[0] + r * np.cos(u) * np.sin(v), c[1] + r * np.sin(u) * np.sin(v), c[2] + r * np.cos(v),
                            color="0.55", alpha=0.4, linewidth=0)
        for i in range(n):
            ax.plot(trail[:, i, 0], trail[:, i, 1], trail[:, i, 2], color=colors[i], lw=1.2)
            ax.scatter(*trail[-1, i], color=colors[i], s=30)
            ax.scatter(*target[i], color=colors[i], marker="*", edgecolors="k", s=60)
        for setter in (ax.set_xlim, ax.set_ylim, ax.set_zlim):
            setter(0, world_size)
        ax.set_xlabel("x (km)")
        ax.set_ylabel("y (km)")
        ax.set_zlabel("z (km)")
    if title:
        ax.set_title(title)
    canvas.draw()
    image = np.asarray(canvas.buffer_rgba())[..., :3].copy()
    return image


def _circle(centre, radius, **kwargs):
    from matplotlib.patches import Circle

    return Circle((float(centre[0]), float(centre[1])), float(radius), **kwargs)
