"""Pictures of what refinement did, in the style of the paper's qualitative figure: the map, every
agent's history, the target's ground truth, its proposals, the refined trajectories, and the tube
(the region TQSA pools from) around the refined best mode. Needs matplotlib (``trnet[viz]``)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from trnet.ops import tube_mask


def _plt():  # type: ignore[no-untyped-def]
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as e:  # pragma: no cover
        raise ImportError("pictures need matplotlib: pip install 'trnet[viz]'") from e
    return plt


def draw_target(ax, history: np.ndarray, history_mask: np.ndarray, target: int,
                future: np.ndarray, proposals: np.ndarray, proposal_scores: np.ndarray,
                refined: np.ndarray, refined_scores: np.ndarray, points: np.ndarray,
                tube_radius: float, title: str = "") -> None:
    """Draw one target agent.

    Args: ``history [N,P,2]``, ``history_mask [N,P]``, ``future [F,2]``, ``proposals``/``refined``
    ``[M,F,2]`` with scores ``[M]``, map ``points [L,2]``; all in one frame. The view fits the
    target's history, ground truth, proposals and refined trajectories.
    """
    best = int(np.argmax(refined_scores))
    own = np.concatenate([history[target][history_mask[target]], future,
                          proposals.reshape(-1, 2), refined.reshape(-1, 2)])
    lo, hi = own.min(0), own.max(0)
    centre = (lo + hi) / 2
    view = max(float((hi - lo).max()) / 2 + 12.0, 25.0)
    if len(points):
        ax.scatter(points[:, 0], points[:, 1], s=1.5, c="0.75", zorder=1, label="map")
        inside = tube_mask(torch.from_numpy(refined[best][None]).float(),
                           torch.from_numpy(points).float(), tube_radius)[0].numpy()
        if inside.any():
            ax.scatter(points[inside, 0], points[inside, 1], s=2.5, c="#f5b041", zorder=2,
                       label=f"tube of best mode (τ={tube_radius:g} m)")
    for f in range(0, refined.shape[1], max(1, refined.shape[1] // 6)):
        ax.add_patch(_circle(refined[best, f], tube_radius))
    for n in range(history.shape[0]):
        h = history[n][history_mask[n]]
        if len(h) > 1:
            ax.plot(h[:, 0], h[:, 1], c="#2e86c1" if n == target else "0.35",
                    lw=2.0 if n == target else 1.0, zorder=4)
    for m in range(proposals.shape[0]):
        ax.plot(refined[m, :, 0], refined[m, :, 1], c="#e74c3c",
                lw=1.0 + 3 * float(refined_scores[m]), zorder=5,
                label="refined (width = score)" if m == 0 else None)
        ax.plot(proposals[m, :, 0], proposals[m, :, 1], ls="--", c="#7d3c98",
                lw=1.0 + 3 * float(proposal_scores[m]), alpha=0.9, zorder=6,
                label="proposals" if m == 0 else None)
    ax.plot(future[:, 0], future[:, 1], c="#27ae60", lw=2.5, zorder=7, label="ground truth")
    ax.scatter(*future[-1], c="#27ae60", s=25, zorder=8)
    ax.set_xlim(centre[0] - view, centre[0] + view)
    ax.set_ylim(centre[1] - view, centre[1] + view)
    ax.set_aspect("equal")
    ax.set_title(title, fontsize=9)
    ax.tick_params(labelsize=7)


def _circle(c: np.ndarray, r: float):  # type: ignore[no-untyped-def]
    from matplotlib.patches import Circle

    return Circle((float(c[0]), float(c[1])), r, fill=False, ls=":", lw=0.6, ec="#f39c12",
                  zorder=3)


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
    handles, labels = axes.flat[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=6, fontsize=8, frameon=False)
    if suptitle:
        fig.suptitle(suptitle, fontsize=11)
    fig.tight_layout(rect=(0, 0.04, 1, 0.97))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
