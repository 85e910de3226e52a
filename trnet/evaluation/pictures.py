"""Pictures of what refinement did, in the style of the paper's qualitative figure: the map, every
agent's history, the target's ground truth, its proposals, the refined trajectories with an arrow
from each proposal's endpoint to its refinement, and the tube (the region TQSA pools from) as a
shaded band. Each panel is zoomed on the target's future and titled with minFDE before and after.
Needs matplotlib (``trnet[viz]``)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np


def _plt():  # type: ignore[no-untyped-def]
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as e:  # pragma: no cover
        raise ImportError("pictures need matplotlib: pip install 'trnet[viz]'") from e
    return plt


def tube_region(ax, waypoints: np.ndarray, radius: float, lim: tuple, color: str = "#f5b041",
                alpha: float = 0.16) -> None:
    """Shade the tube (Algorithm 1: every point within ``radius`` of a waypoint of
    ``waypoints [F,2]``) as a light band over the view ``lim = (x0, x1, y0, y1)``."""
    x0, x1, y0, y1 = lim
    gx, gy = np.meshgrid(np.linspace(x0, x1, 320), np.linspace(y0, y1, 320))
    grid = np.stack([gx, gy], -1).reshape(-1, 1, 2)
    d = np.sqrt(((grid - waypoints[None]) ** 2).sum(-1)).min(1).reshape(gx.shape)
    ax.contourf(gx, gy, d, levels=[-1.0, radius], colors=[color], alpha=alpha, zorder=1.5)


def min_fde(trajectories: np.ndarray, future: np.ndarray) -> float:
    """minFDE over the modes of ``trajectories [M,F,2]`` against ``future [F,2]``."""
    return float(np.linalg.norm(trajectories[:, -1] - future[-1], axis=-1).min())


def draw_target(ax, history: np.ndarray, history_mask: np.ndarray, target: int,
                future: np.ndarray, proposals: np.ndarray, proposal_scores: np.ndarray,
                refined: np.ndarray, refined_scores: np.ndarray, points: np.ndarray,
                tube_radius: float, title: str = "", label: str = "",
                moved: float = 0.3) -> None:
    """Draw one target agent, zoomed on its future.

    Args: ``history [N,P,2]``, ``history_mask [N,P]``, ``future [F,2]``, ``proposals``/``refined``
    ``[M,F,2]`` with scores ``[M]``, map ``points [L,2]``; all in one frame. The view fits the
    target's ground truth, proposals and refined trajectories (and its last second of history).
    The shaded band is the first stage's tube (radius ``tube_radius``) around the proposal whose
    refinement scores highest; an arrow joins each proposal's endpoint to its refined endpoint
    where they are more than ``moved`` metres apart. The title gives minFDE over the modes before
    and after.
    """
    best = int(np.argmax(refined_scores))
    hist = history[target][history_mask[target]]
    own = np.concatenate([hist[-10:], future, proposals.reshape(-1, 2), refined.reshape(-1, 2)])
    lo, hi = own.min(0), own.max(0)
    centre = (lo + hi) / 2
    view = max(float((hi - lo).max()) / 2 + 5.0, 15.0)
    lim = (centre[0] - view, centre[0] + view, centre[1] - view, centre[1] + view)
    tube_region(ax, proposals[best], tube_radius, lim)
    if len(points):
        ax.scatter(points[:, 0], points[:, 1], s=2, c="0.7", zorder=1)
    for n in range(history.shape[0]):
        h = history[n][history_mask[n]]
        if n != target and len(h) > 1:
            ax.plot(h[:, 0], h[:, 1], c="0.45", lw=0.9, zorder=3)
    if len(hist) > 1:
        ax.plot(hist[:, 0], hist[:, 1], c="#2e86c1", lw=2.2, zorder=4)
    for m in range(proposals.shape[0]):  # proposals on top, dashed, so that overlaps show both
        ax.plot(refined[m, :, 0], refined[m, :, 1], c="#e74c3c",
                lw=0.8 + 2.5 * float(refined_scores[m]), alpha=0.85, zorder=5)
        ax.plot(proposals[m, :, 0], proposals[m, :, 1], ls=(0, (3, 2)), c="#6c3483",
                lw=0.6 + 2.0 * float(proposal_scores[m]), zorder=6)
    ax.scatter(refined[:, -1, 0], refined[:, -1, 1], s=14, c="#e74c3c", zorder=7)
    ax.scatter(proposals[:, -1, 0], proposals[:, -1, 1], s=22, marker="x", c="#6c3483",
               linewidths=1.2, zorder=7)
    for m in range(proposals.shape[0]):
        a, b = proposals[m, -1], refined[m, -1]
        if np.linalg.norm(b - a) > moved:
            ax.annotate("", xy=(float(b[0]), float(b[1])), xytext=(float(a[0]), float(a[1])),
                        arrowprops={"arrowstyle": "->", "color": "black", "lw": 0.8,
                                        "shrinkA": 0, "shrinkB": 2}, zorder=8)
    ax.plot(future[:, 0], future[:, 1], c="#27ae60", lw=2.4, alpha=0.8, zorder=4.5)
    ax.scatter(*future[-1], c="#27ae60", s=30, zorder=9)
    before, after = min_fde(proposals, future), min_fde(refined, future)
    head = f"{label}: " if label else ""
    ax.set_title(f"{head}{title}\nminFDE{len(proposals)} {before:.2f} m → {after:.2f} m",
                 fontsize=8.5)
    ax.set_xlim(lim[0], lim[1])
    ax.set_ylim(lim[2], lim[3])
    ax.set_aspect("equal")
    ax.tick_params(labelsize=7)


def legend_handles(tube_radius: float) -> list:
    """Proxy artists for every element :func:`draw_target` draws."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import FancyArrowPatch, Patch

    return [Line2D([], [], ls="", marker="o", ms=3, c="0.7", label="map points"),
            Line2D([], [], c="0.45", lw=0.9, label="other agents' history"),
            Line2D([], [], c="#2e86c1", lw=2.2, label="target's history"),
            Line2D([], [], c="#27ae60", lw=2.4, marker="o", ms=4, label="ground truth"),
            Line2D([], [], c="#6c3483", ls=(0, (3, 2)), lw=1.4, marker="x", ms=5,
                   label="proposals (width = score)"),
            Line2D([], [], c="#e74c3c", lw=1.5, marker="o", ms=4,
                   label="refined (width = score)"),
            FancyArrowPatch((0, 0), (1, 0), arrowstyle="->", color="black",
                            label="proposal endpoint → refined endpoint"),
            Patch(fc="#f5b041", alpha=0.35, label=f"tube of the top mode (τ = {tube_radius:g} m)")]


def _arrow_handler() -> dict:
    from matplotlib.legend_handler import HandlerPatch
    from matplotlib.patches import FancyArrowPatch

    def make(legend, orig_handle, xdescent, ydescent, width, height, fontsize):  # type: ignore
        return FancyArrowPatch((0, height / 2), (width, height / 2), arrowstyle="->",
                               mutation_scale=10, color=orig_handle.get_edgecolor())

    return {FancyArrowPatch: HandlerPatch(patch_func=make)}


def plot_examples(items: Sequence[dict], path: str | Path, tube_radius: float,
                  suptitle: str = "") -> Path:
    """A grid of :func:`draw_target` panels; ``items`` hold its keyword arguments."""
    plt = _plt()
    n = len(items)
    cols = min(2, n)
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5.5 * cols, 5.2 * rows), squeeze=False)
    for ax, item in zip(axes.flat, items):
        draw_target(ax, tube_radius=tube_radius, **item)
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    fig.legend(handles=legend_handles(tube_radius), loc="lower center", ncol=4, fontsize=8,
               frameon=False, handler_map=_arrow_handler())
    if suptitle:
        fig.suptitle(suptitle, fontsize=11)
    fig.tight_layout(rect=(0, 0.07, 1, 0.97))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
