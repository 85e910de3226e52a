"""From trnet batches to per-agent PGP samples and back.

PGP predicts one agent per sample, in that agent's frame. TRNet needs proposals for every agent
of a scene (PIA attends to the neighbours' proposals), in one scene frame. :func:`build_pgp_batch`
turns a trnet :class:`~trnet.data.scene.Batch` (or a list of scenes) into a :class:`PGPBatch`:
one PGP sample per agent, collated into PGP's input dictionary, plus the bookkeeping that puts
each sample's output back at ``[scene, agent]`` in the batch frame.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from trnet.data.batch import collate
from trnet.data.scene import AGENT_TYPES, Batch, Scene
from trnet.types import SceneContext

from .inputs import PGPInputConfig, build_sample, collate_pgp, prepare_scene


@dataclass(frozen=True)
class PGPBatch:
    """PGP inputs for every predicted agent of a batch of scenes.

    ``R`` PGP samples (rows), ``B`` scenes, ``N`` agent slots, ``F`` future steps at PGP's rate.

    Attributes:
        inputs: PGP's input dictionary, batched over the ``R`` rows.
        ground_truth: ``traj`` ``[R,F,2]`` (agent frames), ``traj_valid`` ``[R,F]``, ``evf_gt``.
        rows: ``[R,2]`` long, the ``(scene, agent)`` slot of each row.
        row_origins: ``[R,2]`` and ``row_yaws`` ``[R]``: each row's agent pose in the batch frame.
        origins: ``[B,N,2]``, ``headings`` ``[B,N]``: every agent's current pose.
        agent_mask: ``[B,N]`` agents with a PGP sample; ``target_mask`` ``[B,N]``.
        scene: the map in the batch frame.
        future: ``[B,N,F,2]`` ground truth at PGP's rate in the batch frame, ``future_mask``.
        offsets: ``[B,2]`` batch frame = source frame - offsets.
        stats: counts of what the builder left out or inferred (never silent).
    """

    inputs: dict
    ground_truth: dict
    rows: Tensor
    row_origins: Tensor
    row_yaws: Tensor
    origins: Tensor
    headings: Tensor
    agent_mask: Tensor
    target_mask: Tensor
    scene: SceneContext
    future: Tensor
    future_mask: Tensor
    offsets: Tensor
    scene_ids: list[str]
    stats: dict = field(default_factory=dict, compare=False)

    @property
    def num_rows(self) -> int:
        return int(self.rows.shape[0])

    @property
    def batch_size(self) -> int:
        return int(self.agent_mask.shape[0])

    @property
    def num_agents(self) -> int:
        return int(self.agent_mask.shape[1])


def _as_batch(batch: Batch | Sequence[Scene]) -> Batch:
    if isinstance(batch, Batch):
        if batch.windows is None:
            raise ValueError("build_pgp_batch(batch): expected a Batch built by "
                             "trnet.data.batch.collate (with .windows, the scenes' polylines), "
                             "got one without windows")
        return batch
    scenes = list(batch)
    if not scenes or not all(isinstance(s, Scene) for s in scenes):
        raise TypeError("build_pgp_batch(batch): expected a trnet Batch or a non-empty list of "
                        f"Scene, got {type(batch).__name__}")
    past = max(s.current_index + 1 for s in scenes)
    future = max(s.num_steps - s.current_index - 1 for s in scenes)
    return collate(scenes, past, max(future, 0))


def future_at_pgp_rate(window: Scene, cfg: PGPInputConfig) -> tuple[np.ndarray, np.ndarray]:
    """Every agent's future at PGP's steps ``[A,F,2]`` (window frame) and validity ``[A,F]``."""
    ratio = (1.0 / cfg.rate_hz) / window.dt
    k = round(ratio)
    if k < 1 or abs(ratio - k) > 1e-3:
        raise ValueError(f"Scene {window.scene_id!r}.dt: expected a step that divides "
                         f"{1.0 / cfg.rate_hz:g} s by an integer, got {window.dt:g} s")
    F = cfg.future_steps
    steps = window.current_index + k * np.arange(1, F + 1)
    inside = steps < window.num_steps
    pos = np.zeros((window.num_agents, F, 2), np.float32)
    val = np.zeros((window.num_agents, F), bool)
    pos[:, inside] = window.positions[:, steps[inside]]
    val[:, inside] = window.valid[:, steps[inside]]
    pos[~val] = 0.0
    return pos, val


def build_pgp_batch(batch: Batch | Sequence[Scene], config: PGPInputConfig | None = None,
                    *, agent_types: Sequence[str] = AGENT_TYPES,
                    max_nodes: int | None = None, max_edges: int | None = None,
                    max_vehicles: int | None = None, max_pedestrians: int | None = None,
                    dtype: torch.dtype = torch.float32) -> PGPBatch:
    """One PGP sample per agent of ``agent_types`` in every scene of ``batch``.

    Every agent of the batch with a type in ``agent_types`` gets a sample (targets and
    neighbours alike: TRNet needs the neighbours' proposals). Agents of other types keep their
    slot but ``agent_mask`` False, counted in ``stats["agents_not_predicted:<type>"]``; a target
    of such a type is an error. A list of scenes is first collated with
    :func:`trnet.data.batch.collate` (full windows at each scene's current index).
    """
    config = config or PGPInputConfig()
    b = _as_batch(batch)
    assert b.windows is not None
    unknown = [t for t in agent_types if t not in AGENT_TYPES]
    if unknown:
        raise ValueError(f"build_pgp_batch(agent_types): expected values in {AGENT_TYPES}, got "
                         f"{unknown}")
    B, N = b.batch_size, b.num_agents
    F = config.future_steps
    samples, rows = [], []
    # the [B,N] bookkeeping lives where the batch does (PGP's inputs are built on the CPU and
    # moved to the model chunk by chunk)
    device = b.agent_mask.device
    agent_mask = torch.zeros(B, N, dtype=torch.bool, device=device)
    future = torch.zeros(B, N, F, 2, dtype=dtype, device=device)
    future_mask = torch.zeros(B, N, F, dtype=torch.bool, device=device)
    stats: Counter = Counter()
    for s, window in enumerate(b.windows):
        prepared = prepare_scene(window, config)
        stats[f"lane_successors:{prepared.successor_source}"] += 1
        stats["lanes"] += prepared.stats["lanes"]
        stats["lanes_without_successor"] += prepared.stats["lanes_without_successor"]
        fut, fval = future_at_pgp_rate(window, config)
        n_w = window.num_agents
        future[s, :n_w] = torch.from_numpy(fut)
        future_mask[s, :n_w] = torch.from_numpy(fval)
        for a in range(n_w):
            kind = window.agent_types[a]
            if kind not in agent_types:
                if bool(b.target_mask[s, a]):
                    raise ValueError(f"build_pgp_batch: scene {window.scene_id!r} target "
                                     f"{window.agent_ids[a]!r} has type {kind!r}, which is not "
                                     f"in agent_types={tuple(agent_types)}")
                stats[f"agents_not_predicted:{kind}"] += 1
                continue
            sample = build_sample(window, a, config, prepared)
            stats.update(sample.stats)
            samples.append(sample)
            rows.append((s, a))
            agent_mask[s, a] = True
    if not samples:
        raise ValueError("build_pgp_batch: no agent to predict (check agent_types)")
    inputs, gt = collate_pgp(samples, max_nodes=max_nodes, max_edges=max_edges,
                             max_vehicles=max_vehicles, max_pedestrians=max_pedestrians,
                             max_poses=config.polyline_length,
                             agent_node_dist=config.agent_node_dist, dtype=dtype)
    row_t = torch.as_tensor(rows, dtype=torch.long, device=device)
    stats["rows"] = len(samples)
    return PGPBatch(
        inputs=inputs, ground_truth=gt, rows=row_t,
        row_origins=torch.as_tensor(np.stack([smp.origin for smp in samples]), dtype=dtype,
                                    device=device),
        row_yaws=torch.as_tensor([smp.yaw for smp in samples], dtype=dtype, device=device),
        origins=b.origins.to(dtype), headings=b.headings.to(dtype),
        agent_mask=agent_mask, target_mask=b.target_mask & agent_mask, scene=b.scene,
        future=future, future_mask=future_mask & agent_mask[:, :, None],
        offsets=b.offsets, scene_ids=list(b.scene_ids), stats=dict(stats))


def slice_inputs(inputs: dict, start: int, stop: int) -> dict:
    """Rows ``start:stop`` of a (nested) PGP input dictionary, as fresh tensors (clones), so
    that a model writing into its inputs (the official encoder does) never touches the
    caller's."""
    out: dict = {}
    for k, v in inputs.items():
        if isinstance(v, dict):
            out[k] = slice_inputs(v, start, stop)
        elif isinstance(v, Tensor):
            out[k] = v[start:stop].clone()
        else:
            out[k] = v
    return out
