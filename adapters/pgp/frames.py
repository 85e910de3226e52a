"""PGP's agent frame and the transforms to and from it.

PGP (like the nuScenes ``PredictHelper`` with ``in_agent_frame=True``) expresses everything in the
target agent's frame: origin at the agent's current position, **+y along its heading** and +x to
its right. With the agent's heading ``yaw`` (radians, counter-clockwise from the scene's +x axis),
a scene point ``p`` maps to ``R(pi/2 - yaw) (p - origin)`` with ``R(a)`` the counter-clockwise
rotation by ``a``. Headings map to ``wrap(heading - yaw)`` (0 = straight ahead, positive = to the
agent's left), which is how the official lane-node yaw feature comes out of its
``global_to_local`` once nuScenes' ``correct_yaw`` flips are undone.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Wrap to ``[-pi, pi)``."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def _rot(angle: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)   # [...,2,2]


def to_agent_frame(points: np.ndarray, origin: np.ndarray, yaw: float) -> np.ndarray:
    """``points`` ``[...,2]`` scene frame -> agent frame (+y forward)."""
    r = _rot(np.float64(np.pi / 2 - yaw))
    return (np.asarray(points, dtype=np.float64) - origin) @ r.T


def from_agent_frame(points: np.ndarray, origin: np.ndarray, yaw: float) -> np.ndarray:
    """Inverse of :func:`to_agent_frame`."""
    r = _rot(np.float64(yaw - np.pi / 2))
    return np.asarray(points, dtype=np.float64) @ r.T + origin


def agent_to_scene(local: Tensor, origins: Tensor, yaws: Tensor) -> Tensor:
    """Batched inverse transform in torch.

    Args:
        local: ``[R,...,2]`` points in each row's agent frame.
        origins: ``[R,2]`` agent positions in the scene frame.
        yaws: ``[R]`` agent headings in the scene frame.
    Returns:
        ``[R,...,2]`` scene-frame points.
    """
    a = yaws - torch.pi / 2
    c, s = torch.cos(a), torch.sin(a)
    shape = (-1,) + (1,) * (local.dim() - 2)
    c, s = c.view(shape), s.view(shape)
    x, y = local[..., 0], local[..., 1]
    out = torch.stack((c * x - s * y, s * x + c * y), dim=-1)
    return out + origins.view((-1,) + (1,) * (local.dim() - 2) + (2,))
