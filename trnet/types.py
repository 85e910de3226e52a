"""The data contract between a first stage and TRNet.

Shapes use ``B`` scenes, ``N`` agents, ``M`` modes, ``F`` future steps, ``D`` proposal-feature
channels and ``L`` map points. Every position is in the *scene frame*: one shared Cartesian frame
per scene (for example the Argoverse city frame, or a frame centred on the target). TRNet moves
everything into each target agent's own frame internally, so the choice of scene frame never
changes a result.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, fields

import torch
from torch import Tensor

# A target's first future waypoint is at most one step away: 50 m covers 100 m/s at 2 Hz.
MAX_FIRST_STEP = 50.0
SCORE_SUM_TOLERANCE = 1e-3
FLOAT_DTYPES = (torch.float32, torch.float64)  # what Proposals and SceneContext may hold


def _fail(name: str, expected: str, actual: object, hint: str = "") -> None:
    msg = f"{name}: expected {expected}, got {actual}"
    raise ValueError(msg + (f" ({hint})" if hint else ""))


def _check_shape(name: str, t: object, expected: Sequence[int | None], dtype_kind: str) -> None:
    """``expected`` holds ints or ``None`` (any size); ``dtype_kind`` is float, bool or long."""
    if not isinstance(t, Tensor):
        _fail(name, "a torch.Tensor", type(t).__name__)
    assert isinstance(t, Tensor)
    want = "[" + ",".join("*" if e is None else str(e) for e in expected) + "]"
    if t.dim() != len(expected):
        _fail(name, f"rank {len(expected)} with shape {want}", f"shape {list(t.shape)}")
    for got, exp in zip(t.shape, expected):
        if exp is not None and got != exp:
            _fail(name, f"shape {want}", f"shape {list(t.shape)}")
    if dtype_kind == "float" and not t.is_floating_point():
        _fail(name, "a floating-point tensor", t.dtype)
    if dtype_kind == "bool" and t.dtype != torch.bool:
        _fail(name, "a bool tensor", t.dtype)
    if dtype_kind == "long" and t.dtype not in (torch.int64, torch.int32):
        _fail(name, "an integer (long) tensor", t.dtype)


def _check_finite(name: str, t: Tensor, mask: Tensor | None = None) -> None:
    bad = ~torch.isfinite(t.detach())
    if mask is not None:
        while mask.dim() < bad.dim():
            mask = mask.unsqueeze(-1)
        bad = bad & mask
    if bool(bad.any()):
        idx = tuple(int(i) for i in bad.nonzero()[0])
        _fail(name, "finite values", f"{int(bad.sum())} NaN/inf entries, first at index {idx}")


def _pad_stack(items: Sequence[Tensor], length: int, fill: float | bool = 0) -> Tensor:
    out = items[0].new_full((len(items), length, *items[0].shape[1:]), fill)
    for b, t in enumerate(items):
        out[b, : t.shape[0]] = t
    return out


@dataclass(frozen=True)
class Proposals:
    """The first stage's output for a batch of scenes, in the scene frame.

    Attributes:
        trajectories: ``[B,N,M,F,2]`` float, future positions of every mode of every agent.
        scores: ``[B,N,M]`` float, mode probabilities (each row sums to 1 over ``M``).
        features: ``[B,N,M,D]`` float, the per-mode proposal features TRNet refines.
        origins: ``[B,N,2]`` float, each agent's current position.
        headings: ``[B,N]`` float, each agent's current heading in radians (0 = +x, CCW).
        agent_mask: ``[B,N]`` bool, valid (non-padding) agents; default all True.
        target_mask: ``[B,N]`` bool, the agents to refine; default ``agent_mask``.
        first_stage_loss: optional scalar, the first stage's own training loss, reported by the
            adapter so that end-to-end training can add it (the paper's ``L_total``).
    """

    trajectories: Tensor
    scores: Tensor
    features: Tensor
    origins: Tensor
    headings: Tensor
    agent_mask: Tensor | None = None
    target_mask: Tensor | None = None
    first_stage_loss: Tensor | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        if self.agent_mask is None and isinstance(self.trajectories, Tensor):
            object.__setattr__(
                self,
                "agent_mask",
                torch.ones(self.trajectories.shape[:2], dtype=torch.bool,
                           device=self.trajectories.device),
            )
        if self.target_mask is None:
            object.__setattr__(self, "target_mask", self.agent_mask)

    # --- sizes -------------------------------------------------------------------------------
    @property
    def batch_size(self) -> int:
        return int(self.trajectories.shape[0])

    @property
    def num_agents(self) -> int:
        return int(self.trajectories.shape[1])

    @property
    def num_modes(self) -> int:
        return int(self.trajectories.shape[2])

    @property
    def horizon(self) -> int:
        return int(self.trajectories.shape[3])

    @property
    def feature_dim(self) -> int:
        return int(self.features.shape[-1])

    # --- checks ------------------------------------------------------------------------------
    def validate(self, dtype: torch.dtype | None = None,
                 max_first_step: float | None = MAX_FIRST_STEP) -> Proposals:
        """Raise ``ValueError`` naming the field, the expected and the actual value.

        Frame checks (the mistakes that otherwise only make training worse): headings must lie
        in [-2π, 2π] (degrees are refused), and each target's first waypoint must lie within
        ``max_first_step`` metres of its origin (trajectories in the agent's own frame, or
        relative to it, are refused); ``max_first_step=None`` skips the second check.

        Dtype rule: the float fields are all float32 or all float64 (half precision, float16 or
        bfloat16, is refused: cast with ``.float()``); with ``dtype`` (a model's parameter
        dtype) they must be exactly that. Nothing is cast silently.
        """
        _check_shape("Proposals.trajectories", self.trajectories, [None, None, None, None, 2],
                     "float")
        B, N, M, F, _ = self.trajectories.shape
        sm = tuple(getattr(self.scores, "shape", ()))
        if len(sm) == 3 and sm[:2] == (B, N) and sm[2] != M and sm[2] == F:
            _fail("Proposals.trajectories", f"[B,N,M,F,2] with M={sm[2]} modes (from scores)",
                  f"shape {list(self.trajectories.shape)}",
                  "modes and steps look swapped: pass trajectories.transpose(2, 3)")
        _check_shape("Proposals.scores", self.scores, [B, N, M], "float")
        _check_shape("Proposals.features", self.features, [B, N, M, None], "float")
        _check_shape("Proposals.origins", self.origins, [B, N, 2], "float")
        _check_shape("Proposals.headings", self.headings, [B, N], "float")
        _check_shape("Proposals.agent_mask", self.agent_mask, [B, N], "bool")
        _check_shape("Proposals.target_mask", self.target_mask, [B, N], "bool")
        self._check_dtypes(dtype)
        assert self.agent_mask is not None and self.target_mask is not None
        if M < 1 or F < 1:
            _fail("Proposals.trajectories", "at least one mode and one future step",
                  f"M={M}, F={F}")
        if bool((self.target_mask & ~self.agent_mask).any()):
            _fail("Proposals.target_mask", "targets to be a subset of agent_mask",
                  "a target on a padded agent")
        valid = self.agent_mask
        _check_finite("Proposals.trajectories", self.trajectories, valid)
        _check_finite("Proposals.scores", self.scores, valid)
        _check_finite("Proposals.features", self.features, valid)
        _check_finite("Proposals.origins", self.origins, valid)
        _check_finite("Proposals.headings", self.headings, valid)
        self._check_frames(max_first_step)
        s = self.scores.detach()[valid]
        if s.numel():
            lo, hi = float(s.min()), float(s.max())
            if lo < 0 or hi > 1:
                _fail("Proposals.scores", "probabilities in [0, 1]", f"range [{lo:.4g}, {hi:.4g}]",
                      "pass probabilities, not logits: apply softmax over the M modes")
            err = float((s.sum(-1) - 1).abs().max())
            if err > SCORE_SUM_TOLERANCE:
                _fail("Proposals.scores", "rows summing to 1 over the M modes",
                      f"a row off by {err:.4g}",
                      "pass probabilities, not logits: apply softmax over the M modes")
        return self

    def _check_frames(self, max_first_step: float | None) -> None:
        valid, tm = self.agent_mask, self.target_mask
        assert valid is not None and tm is not None
        h = self.headings.detach()[valid]
        if h.numel() and float(h.abs().max()) > 2 * math.pi + 1e-6:
            _fail("Proposals.headings", "radians in [-2π, 2π]",
                  f"a heading of {float(h.abs().max()):.4g}",
                  "headings look like degrees: pass torch.deg2rad(headings)")
        if max_first_step is None or not bool(tm.any()):
            return
        first = self.trajectories.detach()[tm][:, :, 0]  # [T,M,2]
        gap = (first - self.origins.detach()[tm][:, None]).norm(dim=-1)
        worst = float(gap.max())
        if worst > max_first_step:
            _fail("Proposals.trajectories", f"each target's first waypoint within "
                  f"{max_first_step:g} m of its origin (max_first_step)",
                  f"a first waypoint {worst:.4g} m away",
                  "trajectories must be in the scene frame, like origins; agent-frame or "
                  "origin-relative trajectories need to_scene first (or pass a larger "
                  "max_first_step for very coarse time steps)")

    def _check_dtypes(self, dtype: torch.dtype | None) -> None:
        want = self.trajectories.dtype if dtype is None else dtype
        for name in ("trajectories", "scores", "features", "origins", "headings"):
            got = getattr(self, name).dtype
            if got not in FLOAT_DTYPES:
                _fail(f"Proposals.{name}", "float32 or float64", got,
                      "half precision is not supported: cast with .float()")
            if got != want:
                why = ("the dtype of the model's parameters" if dtype is not None
                       else "the dtype of Proposals.trajectories")
                _fail(f"Proposals.{name}", f"{want} ({why})", got,
                      "cast every field with .to(dtype), or the model with .double()/.float()")

    # --- conversions -------------------------------------------------------------------------
    def to(self, device: torch.device | str) -> Proposals:
        return _map_tensors(self, lambda t: t.to(device))

    def detach(self) -> Proposals:
        return _map_tensors(self, lambda t: t.detach())

    def replace(self, **changes: object) -> Proposals:
        return dataclasses.replace(self, **changes)  # type: ignore[arg-type]

    @classmethod
    def from_list(
        cls,
        trajectories: Sequence[Tensor],
        scores: Sequence[Tensor],
        features: Sequence[Tensor],
        origins: Sequence[Tensor],
        headings: Sequence[Tensor],
        target_mask: Sequence[Tensor] | None = None,
    ) -> Proposals:
        """Pad unbatched per-scene tensors of varying ``N`` into one batch.

        Scene ``b`` gives ``trajectories[b]`` ``[N_b,M,F,2]``, ``scores[b]`` ``[N_b,M]``,
        ``features[b]`` ``[N_b,M,D]``, ``origins[b]`` ``[N_b,2]``, ``headings[b]`` ``[N_b]`` and
        optionally ``target_mask[b]`` ``[N_b]``. Padded agents get uniform scores (so that the
        padding itself is a valid value) and ``agent_mask`` False.
        """
        B = len(trajectories)
        if B == 0:
            _fail("Proposals.from_list(trajectories)", "at least one scene", "an empty list")
        for name, seq in (("scores", scores), ("features", features), ("origins", origins),
                          ("headings", headings)):
            if len(seq) != B:
                _fail(f"Proposals.from_list({name})", f"{B} scenes", f"{len(seq)}")
        sizes = [int(t.shape[0]) for t in trajectories]
        for b in range(B):
            for name, seq in (("scores", scores), ("features", features), ("origins", origins),
                              ("headings", headings)):
                if int(seq[b].shape[0]) != sizes[b]:
                    _fail(f"Proposals.from_list({name}[{b}])", f"{sizes[b]} agents",
                          f"{int(seq[b].shape[0])}")
        n = max(sizes)
        M = int(trajectories[0].shape[1])
        agent_mask = torch.zeros(B, n, dtype=torch.bool, device=trajectories[0].device)
        for b, s in enumerate(sizes):
            agent_mask[b, :s] = True
        sc = _pad_stack(scores, n, 1.0 / M)
        tm = None
        if target_mask is not None:
            tm = _pad_stack([t.bool() for t in target_mask], n, False)
        return cls(
            trajectories=_pad_stack(trajectories, n),
            scores=sc,
            features=_pad_stack(features, n),
            origins=_pad_stack(origins, n),
            headings=_pad_stack(headings, n),
            agent_mask=agent_mask,
            target_mask=tm,
        )


@dataclass(frozen=True)
class SceneContext:
    """Map points of a batch of scenes, in the scene frame.

    Attributes:
        points: ``[B,L,2]`` float, map point positions (``L`` padded per batch; may be 0).
        point_types: ``[B,L]`` long, an attribute index in ``[0, num_point_types)``
            (see :mod:`trnet.point_types`).
        point_mask: ``[B,L]`` bool, valid points; a scene with no map has no valid point.

    Padded points (``point_mask`` False) are set to zero on construction, so whatever a caller
    leaves there (a NaN, say) never reaches a computation; their ``point_types`` are left as
    they are, and are never read.
    """

    points: Tensor
    point_types: Tensor
    point_mask: Tensor

    def __post_init__(self) -> None:
        p, m = self.points, self.point_mask
        # always, without a data-dependent test, so that the exported graph stays static
        if (isinstance(p, Tensor) and isinstance(m, Tensor) and m.dtype == torch.bool
                and p.dim() == 3 and tuple(m.shape) == tuple(p.shape[:2])):
            object.__setattr__(self, "points", p.masked_fill(~m[..., None], 0.0))

    @property
    def num_points(self) -> int:
        return int(self.points.shape[1])

    def validate(self, batch_size: int | None = None,
                 num_point_types: int | None = None) -> SceneContext:
        _check_shape("SceneContext.points", self.points, [batch_size, None, 2], "float")
        B, L, _ = self.points.shape
        _check_shape("SceneContext.point_types", self.point_types, [B, L], "long")
        _check_shape("SceneContext.point_mask", self.point_mask, [B, L], "bool")
        _check_finite("SceneContext.points", self.points, self.point_mask)
        if num_point_types is not None:
            t = self.point_types[self.point_mask]
            if t.numel() and (int(t.min()) < 0 or int(t.max()) >= num_point_types):
                _fail("SceneContext.point_types", f"indices in [0, {num_point_types})",
                      f"range [{int(t.min())}, {int(t.max())}]",
                      "raise TRNetConfig.num_point_types")
        return self

    def to(self, device: torch.device | str) -> SceneContext:
        return _map_tensors(self, lambda t: t.to(device))

    @classmethod
    def empty(cls, batch_size: int, device: torch.device | str = "cpu") -> SceneContext:
        """A batch of scenes with no map at all (zero points)."""
        return cls(
            points=torch.zeros(batch_size, 0, 2, device=device),
            point_types=torch.zeros(batch_size, 0, dtype=torch.long, device=device),
            point_mask=torch.zeros(batch_size, 0, dtype=torch.bool, device=device),
        )

    @classmethod
    def from_list(cls, points: Sequence[Tensor], point_types: Sequence[Tensor]) -> SceneContext:
        """Pad per-scene ``points[b]`` ``[L_b,2]`` and ``point_types[b]`` ``[L_b]``."""
        B = len(points)
        if len(point_types) != B:
            _fail("SceneContext.from_list(point_types)", f"{B} scenes", len(point_types))
        sizes = [int(p.shape[0]) for p in points]
        n = max(sizes) if sizes else 0
        device = points[0].device if B else torch.device("cpu")
        mask = torch.zeros(B, n, dtype=torch.bool, device=device)
        for b, s in enumerate(sizes):
            mask[b, :s] = True
        pts = torch.zeros(B, n, 2, device=device,
                          dtype=points[0].dtype if B else torch.float32)
        types = torch.zeros(B, n, dtype=torch.long, device=device)
        for b in range(B):
            pts[b, : sizes[b]] = points[b]
            types[b, : sizes[b]] = point_types[b].long()
        return cls(pts, types, mask)


@dataclass(frozen=True)
class Refined:
    """TRNet's output, in the scene frame.

    Attributes:
        trajectories: ``[B,N,M,F,2]`` refined Laplace locations.
        scales: ``[B,N,M,F,2]`` Laplace scales (> 0).
        logits: ``[B,N,M]`` classification logits over the modes.
        scores: ``[B,N,M]`` ``softmax(logits)``.
        proposals: the input :class:`Proposals` (for non-target agents the refined trajectories
            and scores are copies of the proposals').
        stages: every refinement stage's own output, first to last (the last is this object's
            own fields); ``None`` for a hand-built ``Refined``.
    """

    trajectories: Tensor
    scales: Tensor
    logits: Tensor
    scores: Tensor
    proposals: Proposals
    stages: tuple[Refined, ...] | None = field(default=None, compare=False, repr=False)

    def to(self, device: torch.device | str) -> Refined:
        stages = None if self.stages is None else tuple(
            Refined(s.trajectories.to(device), s.scales.to(device), s.logits.to(device),
                    s.scores.to(device), s.proposals.to(device)) for s in self.stages)
        return Refined(self.trajectories.to(device), self.scales.to(device),
                       self.logits.to(device), self.scores.to(device), self.proposals.to(device),
                       stages)


def _map_tensors(obj, fn):  # type: ignore[no-untyped-def]
    changes = {}
    for f in fields(obj):
        v = getattr(obj, f.name)
        if isinstance(v, Tensor):
            changes[f.name] = fn(v)
    return dataclasses.replace(obj, **changes)
