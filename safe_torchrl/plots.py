"""The paper's figures (Figs. 6–10) as PNGs, drawn without a display (matplotlib's Agg canvas).

Every function takes plain numbers (curves, the summary dict, the trajectory arrays of
:func:`safe_torchrl.evaluation.evaluate` with ``record=True``) and writes one PNG.
"""

from __future__ import annotations

from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Rectangle

__all__ = ["plot_curves", "plot_test_collisions", "plot_trajectories", "plot_drone_signals", "COLORS", "LABELS"]

LABELS = {
    "maddpg_cbf": "MADDPG-CBF", "iddpg_cbf": "IDDPG-CBF", "maddpg": "MADDPG", "iddpg": "IDDPG",
    "maddpg_filter": "MADDPG + CBF filter", "iddpg_filter": "IDDPG + CBF filter",
}
COLORS = {
    "maddpg_cbf": "tab:red", "iddpg_cbf": "tab:orange", "maddpg": "tab:blue", "iddpg": "tab:green",
    "maddpg_filter": "tab:purple", "iddpg_filter": "tab:brown",
}
INIT_TITLES = {"safe": "safe initialisation (SI)", "unsafe": "unsafe initialisation (UI)"}
INIT_COLORS = {"safe": "tab:gray", "unsafe": "tab:olive"}

Curve = Tuple[np.ndarray, np.ndarray]


def _save(fig: Figure, path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    return path


def _label(name: str) -> str:
    return LABELS.get(name, name)


def plot_curves(curves: Dict[str, Dict[str, List[Curve]]], ylabel: str, path, *, title: str = "",
                log: bool = False) -> Path:
    """One panel per initialisation; per algorithm the mean over seeds and the min–max band.

    ``curves[name][init]`` is a list of (frames, values) per seed; seeds are put on the frames
    of the shortest one (runs of a sweep log at the same frame counts).
    """
    inits = sorted({init for per in curves.values() for init in per}, key=lambda i: (i != "safe", i))
    fig = Figure(figsize=(5.2 * max(1, len(inits)), 3.8), layout="constrained")
    axes = fig.subplots(1, max(1, len(inits)), squeeze=False)[0]
    for ax, init in zip(axes, inits):
        for name, per in curves.items():
            seeds = [c for c in per.get(init, []) if len(c[0])]
            if not seeds:
                continue
            n = min(len(c[0]) for c in seeds)
            x = seeds[0][0][:n]
            y = np.stack([c[1][:n] for c in seeds])
            color = COLORS.get(name)
            count = f"{len(seeds)} seed" + ("s" if len(seeds) != 1 else "")
            ax.plot(x, y.mean(0), color=color, label=f"{_label(name)} ({count})")
            if len(seeds) > 1:
                ax.fill_between(x, y.min(0), y.max(0), color=color, alpha=0.2, linewidth=0)
        if log:
            ax.set_yscale("symlog", linthresh=1.0)
        ax.set_title(INIT_TITLES.get(init, init))
        ax.set_xlabel("training frames")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def plot_test_collisions(summary: dict, path) -> Path:
    """Grouped bars: test collisions per drone (mean over seeds) per algorithm, SI and UI (Fig. 8)."""
    names = [n for n in LABELS if n in summary] + [n for n in summary if n not in LABELS]
    inits = [i for i in INIT_TITLES if any(i in summary[n] for n in names)]
    fig = Figure(figsize=(7.5, 3.8), layout="constrained")
    ax = fig.subplots()
    width = 0.8 / len(inits)
    for k, init in enumerate(inits):
        values = [summary[n].get(init, {}).get("test_collisions_per_drone") for n in names]
        xs = np.arange(len(names)) + (k - (len(inits) - 1) / 2) * width
        ax.bar(xs, [v or 0.0 for v in values], width, label=INIT_TITLES[init], color=INIT_COLORS[init])
        for x, v in zip(xs, values):
            ax.text(x, (v or 0.0), "n/a" if v is None else f"{v:.2f}", ha="center", va="bottom", fontsize=7)
    ax.set_xticks(np.arange(len(names)), [_label(n) for n in names], rotation=20, ha="right", fontsize=8)
    ax.set_ylabel("test collisions per drone (contact-steps / episode)")
    ax.set_title("Test collisions, 100 deterministic episodes per seed")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="y")
    return _save(fig, path)


def _draw_scene(ax, traj: dict, episode: int, three_d: bool) -> None:
    pos = traj["positions"][episode]  # [T+1, N, d]
    targets, obstacles, radii = traj["targets"][episode], traj["obstacles"][episode], traj["radii"][episode]
    n = pos.shape[1]
    colors = [f"C{i}" for i in range(n)]
    if three_d:
        u, v = np.mgrid[0:2 * np.pi:24j, 0:np.pi:12j]
        for c, r in zip(obstacles, radii):
            ax.plot_surface(c[0] + r * np.cos(u) * np.sin(v), c[1] + r * np.sin(u) * np.sin(v),
                            c[2] + r * np.cos(v), color="k", alpha=0.25, linewidth=0)
        for low, high in traj.get("buildings", ()):
            ax.bar3d(*low, *(high - low), color="k", alpha=0.2, shade=False)
        for i in range(n):
            ax.plot(pos[:, i, 0], pos[:, i, 1], pos[:, i, 2], color=colors[i], lw=1.5)
            ax.scatter(*pos[0, i], color=colors[i], marker="o", s=20)
            ax.scatter(*targets[i], color=colors[i], marker="x", s=40)
        return
    for c, r in zip(obstacles, radii):
        ax.add_patch(Circle(c, r, color="k", alpha=0.35))
    for low, high in traj.get("buildings", ()):
        ax.add_patch(Rectangle(low, *(high - low), color="k", alpha=0.35))
    for i in range(n):
        ax.plot(pos[:, i, 0], pos[:, i, 1], color=colors[i], lw=1.5, label=f"drone {i + 1}")
        ax.plot(*pos[0, i], "o", color=colors[i], ms=4)
        ax.plot(*targets[i], "x", color=colors[i], ms=8, mew=2)
        ax.add_patch(Circle(pos[-1, i], traj.get("drone_radius", 0.1), fill=False, color=colors[i], lw=0.8))
    ax.set_aspect("equal")


def plot_trajectories(trajectories: Dict[str, dict], path, *, episode: int = 0, world_size: Optional[float] = None,
                      title: str = "") -> Path:
    """One test round per algorithm, same scene (Fig. 9): paths (o start, x target), obstacles."""
    names = list(trajectories)
    three_d = next(iter(trajectories.values()))["positions"].shape[-1] == 3
    cols = min(3, len(names))
    rows = -(-len(names) // cols)
    fig = Figure(figsize=(4.2 * cols, 4.2 * rows), layout="constrained")
    for k, name in enumerate(names):
        traj = trajectories[name]
        ax = fig.add_subplot(rows, cols, k + 1, **({"projection": "3d"} if three_d else {}))
        _draw_scene(ax, traj, episode, three_d)
        ok = bool(traj["success"][episode])
        ax.set_title(f"{_label(name)}: {'success' if ok else 'failure'}", fontsize=9)
        if world_size is not None:  # the world is [0, world_size]^d
            ax.set_xlim(0, world_size)
            ax.set_ylim(0, world_size)
            if three_d:
                ax.set_zlim(0, world_size)
        ax.set_xlabel("x (km)")
        ax.set_ylabel("y (km)")
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def plot_drone_signals(traj: dict, path, *, episode: int = 0, drone: int = 0, u_max: Optional[float] = None,
                       dt: float = 1.0, title: str = "") -> Path:
    """Fig. 10 for one drone: barrier values (teammates and obstacles), target distance,
    executed (and nominal) accelerations with their bounds, and position, over time."""
    h_team = traj["h_team"][episode, :, drone]  # [T+1, N] (inf on the diagonal)
    h_obs = traj["h_obstacle"][episode, :, drone]  # [T+1, M]
    t = np.arange(h_team.shape[0]) * dt
    fig = Figure(figsize=(10, 7), layout="constrained")
    axes = fig.subplots(2, 2)
    ax = axes[0, 0]
    k = 1
    for j in range(h_team.shape[1]):
        if j == drone:
            continue
        ax.plot(t, h_team[:, j], label=f"h{k}: drone {j + 1}")
        k += 1
    for j in range(h_obs.shape[1]):
        ax.plot(t, h_obs[:, j], "--", label=f"h{k}: obstacle {j + 1}")
        k += 1
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_yscale("symlog", linthresh=0.01)
    ax.set_title("barrier values h = ‖Δp‖² − δ² (≥ 0 safe)", fontsize=9)
    ax.legend(fontsize=7)
    ax = axes[0, 1]
    ax.plot(t, traj["target_distance"][episode, :, drone])
    ax.set_yscale("log")
    ax.set_title("distance to target (km)", fontsize=9)
    ax = axes[1, 0]
    act = traj["actions"][episode, :, drone]  # [T, d]
    ta = t[1:]
    for c in range(act.shape[-1]):
        ax.step(ta, act[:, c], where="post", label=f"u_{'xyz'[c]} (executed)")
    if "nominal_actions" in traj:
        nom = traj["nominal_actions"][episode, :, drone]
        for c in range(nom.shape[-1]):
            ax.step(ta, nom[:, c], where="post", ls=":", lw=0.8, label=f"u_{'xyz'[c]} (nominal)")
    if u_max is not None:
        for s in (-1, 1):
            ax.axhline(s * u_max, color="k", ls="--", lw=0.8)
    ax.set_title("acceleration (km/s²), bounds dashed", fontsize=9)
    ax.legend(fontsize=7)
    ax = axes[1, 1]
    pos = traj["positions"][episode, :, drone]
    tgt = traj["targets"][episode, drone]
    for c in range(pos.shape[-1]):
        line, = ax.plot(t, pos[:, c], label=f"{'xyz'[c]}")
        ax.axhline(tgt[c], color=line.get_color(), ls=":", lw=0.8)
    ax.set_title("position (km), target dotted", fontsize=9)
    ax.legend(fontsize=7)
    for ax in axes.flat:
        ax.set_xlabel("time (s)")
        ax.grid(alpha=0.3)
    fig.suptitle(title or f"drone {drone + 1}, test episode {episode}")
    return _save(fig, path)
