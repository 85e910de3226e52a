"""Synthetic scenes for HiVT tests and benchmarks: moving agents (every heading well defined),
gaps in the tracks, road polylines, in any frame."""

from __future__ import annotations

import math

import numpy as np
import torch

from trnet.data.scene import Scene
from trnet.point_types import CROSSWALK, ROAD_CENTERLINE
from trnet.types import Proposals, SceneContext


def synthetic_scene(seed: int = 0, n_agents: int = 8, steps: int = 50, current: int = 19,
                    with_map: bool = True, gaps: bool = True, origin=(1000.0, -500.0),
                    scene_id: str = "7", n_roads: int = 5, road_points: tuple[int, int] = (2, 30),
                    extent: float = 40.0) -> Scene:
    """Moving agents (no zero displacement, so every heading is well defined) within
    ``extent`` metres of ``origin``, with gaps in agents 1-5, ``n_roads`` straight road
    polylines at 2 m spacing, one crosswalk and one single-point road."""
    rng = np.random.default_rng(seed)
    A, T = n_agents, steps
    start = rng.uniform(-extent, extent, (A, 2))
    heading = rng.uniform(-np.pi, np.pi, A)
    speed = rng.uniform(0.3, 1.5, A)
    turn = rng.uniform(-0.03, 0.03, A)
    t = np.arange(T)
    ang = heading[:, None] + turn[:, None] * t[None]
    vel = np.stack((np.cos(ang), np.sin(ang)), -1) * speed[:, None, None]
    pos = start[:, None] + np.cumsum(vel, 1) + np.asarray(origin)
    valid = np.ones((A, T), bool)
    if gaps and A > 3:
        valid[1, :current - 5] = False          # starts late
        valid[2, current + 3:] = False          # ends early
        valid[3, 5:8] = False                   # a gap in the past
        if A > 4:
            valid[4, :current] = False          # seen only now: fewer than 2 steps
        if A > 5:
            valid[5, current - 2:current + 1] = False  # not seen now
    headings = np.where(valid, ang, 0.0).astype(np.float32)
    polylines, types = [], []
    if with_map:
        for _ in range(n_roads):
            a = rng.uniform(-np.pi, np.pi)
            s = rng.uniform(-extent - 10, extent + 10, 2) + np.asarray(origin)
            n = int(rng.integers(road_points[0], road_points[1] + 1))
            pts = s + np.stack((np.cos(a), np.sin(a))) * 2.0 * np.arange(n)[:, None]
            polylines.append(pts.astype(np.float32))
            types.append(ROAD_CENTERLINE)
        corner = np.asarray(origin, np.float32)[None]
        polylines.append(corner + np.float32([[0, 0], [3, 0], [3, 3]]))
        types.append(CROSSWALK)
        polylines.append(np.asarray(origin, np.float32)[None] + np.float32([[1, 1]]))
        types.append(ROAD_CENTERLINE)  # a single-point road: no vector
    return Scene(scene_id=scene_id, positions=np.where(valid[..., None], pos, 0).astype(np.float32),
                 headings=headings, valid=valid, agent_ids=[f"a{i}" for i in range(A)],
                 agent_types=["vehicle"] * A, target_indices=np.array([0]), current_index=current,
                 dt=0.1, map_polylines=polylines, map_types=np.array(types, np.int64), city="MIA",
                 meta={"object_types": (["AGENT"] + (["AV"] if A > 1 else [])
                                        + ["OTHERS"] * (A - 2))})


def transformed(scene: Scene, angle: float, shift) -> Scene:
    """The same scene rotated by ``angle`` about the source origin and translated by ``shift``."""
    c, s = np.cos(angle), np.sin(angle)
    R = np.array([[c, -s], [s, c]])

    def tf(p):
        return (np.asarray(p, np.float64) @ R.T + np.asarray(shift)).astype(np.float32)

    pos = np.where(scene.valid[..., None], tf(scene.positions), 0).astype(np.float32)
    head = np.where(scene.valid, scene.headings + angle, 0).astype(np.float32)
    return Scene(scene_id=scene.scene_id, positions=pos, headings=head, valid=scene.valid.copy(),
                 agent_ids=list(scene.agent_ids), agent_types=list(scene.agent_types),
                 target_indices=scene.target_indices.copy(), current_index=scene.current_index,
                 dt=scene.dt, map_polylines=[tf(p) for p in scene.map_polylines],
                 map_types=scene.map_types.copy(), city=scene.city, meta=dict(scene.meta))


def av1_sized_scenes(batch: int = 32, seed: int = 0, spread: int = 0) -> list[Scene]:
    """Scenes of Argoverse 1 size for benchmarks: 38 agents over 50 steps within 48 m of the
    centre and 16 roads of 38 points. Built with :func:`~trnet.adapters.hivt.build_scenes`,
    32 of them give per scene about 630 agent pairs within 50 m per step, 550 lane vectors and
    6,900 lane-agent edges (the official benchmark's scenes: 617, 545 and 7,692). ``spread``:
    scene ``b`` has ``38 - spread + (7 b) mod (2 spread + 1)`` agents instead (scenes that
    differ in size, about 38 on average)."""
    return [synthetic_scene(seed + b, n_agents=38 - spread + (7 * b) % (2 * spread + 1),
                            n_roads=16, road_points=(38, 38), extent=48.0, scene_id=str(b))
            for b in range(batch)]


def av_like_proposals(B: int, N: int, M: int, F: int, D: int = 128, seed: int = 0,
                      extent: float = 100.0) -> Proposals:
    """Agents spread over ``extent`` metres, speeds up to 15 m/s at 10 Hz, curving modes."""
    g = torch.Generator().manual_seed(seed)
    origins = (torch.rand(B, N, 2, generator=g) - 0.5) * extent
    headings = (torch.rand(B, N, generator=g) * 2 - 1) * math.pi
    speed = torch.rand(B, N, 1, 1, generator=g) * 1.5  # metres per 0.1 s step
    turn = (torch.rand(B, N, M, 1, generator=g) - 0.5) * 0.06
    t = torch.arange(1, F + 1).float()
    ang = headings[..., None, None] + turn * t
    step = torch.stack([ang.cos(), ang.sin()], -1) * speed[..., None]
    traj = origins[:, :, None, None] + step.cumsum(3)
    scores = torch.softmax(torch.randn(B, N, M, generator=g), -1)
    return Proposals(traj, scores, torch.randn(B, N, M, D, generator=g), origins, headings)


def random_scene(B: int, L: int, seed: int = 1, extent: float = 200.0) -> SceneContext:
    g = torch.Generator().manual_seed(seed)
    pts = (torch.rand(B, L, 2, generator=g) - 0.5) * extent
    return SceneContext(pts, torch.randint(0, 5, (B, L), generator=g),
                        torch.ones(B, L, dtype=torch.bool))
