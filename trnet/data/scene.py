"""The scene record every reader produces, and the batch every model consumes.

A :class:`Scene` is one recorded (or simulated) scene at a fixed rate: every agent's track with
per-step validity, the target agent(s), map polylines with types, and the index of the current
step. Readers return scenes in the source's own frame (the Argoverse city frame, say); windowing
and batching (:mod:`trnet.data.batch`) recentre each scene for numerical safety and record the
offset.
"""

from __future__ import annotations

import dataclasses
from collections import Counter
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from trnet.types import SceneContext

AGENT_TYPES = ("vehicle", "pedestrian", "cyclist", "other")


@dataclass
class Scene:
    """One scene, unbatched, as numpy arrays.

    Attributes:
        scene_id: a stable identifier (file stem, scenario id, ...).
        positions: ``[A,T,2]`` float32, or float64 where the source's coordinates are large
            (the AV1 and AV2 readers keep float64: city frames), x/y in metres, in
            the source frame. Batching recentres in float64 before casting to float32.
        headings: ``[A,T]`` float32, radians (0 = +x, counter-clockwise).
        valid: ``[A,T]`` bool, whether the agent was observed at that step.
        agent_ids: ``A`` strings.
        agent_types: ``A`` strings from :data:`AGENT_TYPES`.
        target_indices: ``[K]`` int64, indices into the agent axis of the agents to predict.
        current_index: the step ``t`` of "now": the past is ``[:t+1]``, the future ``[t+1:]``.
        dt: seconds per step.
        map_polylines: list of ``[P_i,2]`` float32 (or float64, like ``positions``) polylines in
            the same frame (may be empty).
        map_types: ``[len(map_polylines)]`` int64 point types from :mod:`trnet.point_types`.
        city: the city / map name, when the source has one.
        meta: free-form JSON-serialisable extras (source file, dataset name, ...).
    """

    scene_id: str
    positions: np.ndarray
    headings: np.ndarray
    valid: np.ndarray
    agent_ids: list[str]
    agent_types: list[str]
    target_indices: np.ndarray
    current_index: int
    dt: float
    map_polylines: list[np.ndarray] = field(default_factory=list)
    map_types: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    city: str | None = None
    meta: dict = field(default_factory=dict)

    @property
    def num_agents(self) -> int:
        return int(self.positions.shape[0])

    @property
    def num_steps(self) -> int:
        return int(self.positions.shape[1])


@dataclass(frozen=True)
class Batch:
    """A padded batch of windows, ready for a first stage and for TRNet.

    ``P`` past steps (the last one is "now"), ``F`` future steps. Positions are in the *batch
    scene frame*: the source frame translated by ``-offsets[b]`` (no rotation), so that
    coordinates stay small.

    Attributes:
        history: ``[B,N,P,2]`` past positions; ``history_mask`` ``[B,N,P]`` bool.
        history_headings: ``[B,N,P]`` past headings.
        future: ``[B,N,F,2]`` ground truth; ``future_mask`` ``[B,N,F]`` bool.
        origins: ``[B,N,2]`` current positions; ``headings`` ``[B,N]`` current headings.
        agent_mask: ``[B,N]`` valid agents; ``target_mask`` ``[B,N]`` agents to predict/refine.
        agent_types: ``[B,N]`` long, index into :data:`AGENT_TYPES`.
        scene: the map as a :class:`~trnet.types.SceneContext`.
        offsets: ``[B,2]`` float64, the translation from the source frame (unrounded).
        scene_ids: ``B`` strings.
        excluded_agents: per reason, a ``B``-list of how many agents of each scene were left out
            (``"no_current_step"``: not observed at the current step; ``"over_max_agents"``:
            beyond ``max_agents``). Never silent: :func:`trnet.data.batch.collate` fills it.
        windows: the ``B`` windowed scenes in the batch frame (agents in batch order, map
            translated and cropped like ``scene``), for adapters that need polylines or map
            metadata (lane ids, ...); ``None`` when the batch was built by hand.
    """

    history: Tensor
    history_mask: Tensor
    history_headings: Tensor
    future: Tensor
    future_mask: Tensor
    origins: Tensor
    headings: Tensor
    agent_mask: Tensor
    target_mask: Tensor
    agent_types: Tensor
    scene: SceneContext
    offsets: Tensor
    scene_ids: list[str]
    excluded_agents: dict[str, list[int]] = field(default_factory=dict, compare=False)
    windows: list[Scene] | None = field(default=None, compare=False, repr=False)

    @property
    def batch_size(self) -> int:
        return int(self.history.shape[0])

    @property
    def num_agents(self) -> int:
        return int(self.history.shape[1])

    def to(self, device: torch.device | str) -> Batch:
        """Move every tensor (and the map) to ``device``; lists and windows are shared."""
        changes: dict[str, object] = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, Tensor):
                changes[f.name] = v.to(device)
        changes["scene"] = self.scene.to(device)
        return dataclasses.replace(self, **changes)  # type: ignore[arg-type]


@dataclass
class SkipReport:
    """What a reader left out, and why: counts per reason and the names (files, scenes) involved.

    Readers never drop input silently; they return a report next to their scenes. ``kept``
    counts the scenes produced; ``counts[reason]`` the items left out for ``reason`` (files,
    windows, or tracks, as the reason says); ``names[reason]`` the files / scenes involved.
    """

    kept: int = 0
    counts: Counter = field(default_factory=Counter)
    names: dict[str, list[str]] = field(default_factory=dict)

    def add(self, reason: str, name: str, n: int = 1) -> None:
        self.counts[reason] += n
        self.names.setdefault(reason, []).append(name)

    @property
    def skipped(self) -> int:
        return int(sum(self.counts.values()))

    def merge(self, other: SkipReport) -> SkipReport:
        self.kept += other.kept
        self.counts.update(other.counts)
        for reason, names in other.names.items():
            self.names.setdefault(reason, []).extend(names)
        return self

    def to_dict(self) -> dict:
        return {"kept": self.kept, "counts": dict(self.counts),
                "names": {k: list(v) for k, v in self.names.items()}}

    @classmethod
    def coerce(cls, report: object) -> SkipReport:
        """Accept a :class:`SkipReport`, its ``to_dict()`` form, or any object with ``kept`` /
        ``counts`` / ``names`` attributes (reports written by other readers)."""
        if isinstance(report, cls):
            return report
        if report is None:
            return cls()
        get = report.get if isinstance(report, dict) else (
            lambda k, d=None: getattr(report, k, d))
        out = cls(kept=int(get("kept", 0) or 0))
        for reason, n in dict(get("counts", {}) or {}).items():
            out.counts[str(reason)] += int(n)
        for reason, names in dict(get("names", {}) or {}).items():
            out.names[str(reason)] = [str(x) for x in names]
        return out

    def summary(self, max_names: int = 5) -> str:
        """One line per reason, with the first few names."""
        lines = [f"kept {self.kept} scenes; left out {self.skipped} items"
                 + (":" if self.counts else "")]
        for reason, n in sorted(self.counts.items()):
            names = self.names.get(reason, [])
            shown = ", ".join(names[:max_names]) + (" ..." if len(names) > max_names else "")
            lines.append(f"  {reason}: {n}" + (f" ({shown})" if shown else ""))
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.summary()
