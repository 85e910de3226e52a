"""TRNet: the trajectory refinement network of R-Pred (Sec. 4.2).

Data flow for the ``T`` target agents of a batch (each in its own frame: origin at its current
position, +x along its heading)::

    features [T,M,D] --proj--> x [T,M,d]  (+ embedding of the proposal in the target's frame)
    TQSA:  x attends to the map points in each proposal's tube     -> t [T,M,d]
    PIA:   x attends to neighbours' proposals grouped with it       -> p [T,M,d]
    head:  j = [t, p] -> per-mode Laplace (loc, scale) [T,M,F,2]x2, and logits over M from
           the concatenation of all M joint features ("concat") or each mode's own with an
           order-free summary ("per_mode"); with identity_init both are corrections that start
           at zero, so a fresh head returns its input
    cascade: num_stages such passes, each around the previous pass's output (detached)

Non-target agents pass through unchanged (their proposals are copied into :class:`Refined`).
Because every target works in its own frame and the masks depend only on distances, refinement is
equivariant to rotating and translating the whole scene.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as Fn
from torch import Tensor, nn

from trnet.config import TRNetConfig
from trnet.io.checkpoint import WEIGHTS_NAME, load_strict, read_head, save_head
from trnet.model.frames import rotation, to_local, to_scene
from trnet.model.stage import RefinementStage, target_bytes
from trnet.types import Proposals, Refined, SceneContext


class TRNet(nn.Module):
    """The refinement head. ``forward(proposals, scene) -> Refined``; see the module docstring.

    ``num_stages`` :class:`RefinementStage` s run in turn (``self.stages``); stage ``k`` takes
    stage ``k-1``'s refined trajectories and scores, detached, with the first stage's features.
    """

    def __init__(self, config: TRNetConfig) -> None:
        super().__init__()
        if not isinstance(config, TRNetConfig):
            raise TypeError(f"TRNet(config): expected a TRNetConfig, got {type(config).__name__}")
        self.config = cfg = config
        self.stages = nn.ModuleList(RefinementStage(cfg, cfg.stage_tube_radius(k))
                                    for k in range(cfg.num_stages))

    # --- public ------------------------------------------------------------------------------
    def forward(self, proposals: Proposals, scene: SceneContext | None = None) -> Refined:
        cfg = self.config
        proposals.validate(dtype=next(self.parameters()).dtype)
        self._check_sizes(proposals)
        B = proposals.trajectories.shape[0]
        if scene is None:
            scene = SceneContext.empty(B, proposals.trajectories.device)
        scene.validate(B, cfg.num_point_types)

        am = proposals.agent_mask
        assert am is not None and proposals.target_mask is not None
        traj, scores, feats, origins, headings = zero_padding(
            proposals.trajectories, proposals.scores, proposals.features, proposals.origins,
            proposals.headings, am)

        b_idx, n_idx = proposals.target_mask.nonzero(as_tuple=True)  # [T]
        o, rot = origins[b_idx, n_idx], rotation(headings[b_idx, n_idx])  # [T,2], [T,2,2]
        outputs: list[Refined] = []
        for k, stage in enumerate(self.stages):
            if k:  # the cascade: refine the previous stage's output, without its gradient
                traj, scores = outputs[-1].trajectories.detach(), outputs[-1].scores.detach()
            loc, scale, logits_t = self._refine_in_chunks(
                stage, traj, scores, feats, headings, am, b_idx, n_idx, o, rot, scene)
            outputs.append(Refined(*scatter_targets(traj, scores, b_idx, n_idx, o, rot, loc,
                                                    scale, logits_t), proposals))
        return dataclasses.replace(outputs[-1], stages=tuple(outputs))

    def loss(self, refined: Refined, future: Tensor, future_mask: Tensor | None = None
             ) -> dict[str, Tensor]:
        """Winner-takes-all Laplace NLL plus cross-entropy toward the winning mode, summed over
        the stages with ``stage_loss_weights``.

        Args:
            refined: this model's output.
            future: ``[B,N,F,2]`` ground truth in the scene frame.
            future_mask: ``[B,N,F]`` bool, valid steps (default all).

        Returns ``{"total", "reg", "cls"}`` (``reg`` and ``cls`` of the last stage; with several
        stages also ``"stage{k}"``, each stage's unweighted ``reg + cls``). The winner ``m*``
        minimises the ADE over valid steps; ``reg`` is the NLL of ``m*`` (summed over x/y,
        averaged over valid steps, then over targets), computed in each target's frame where
        the Laplace scales live. Only target agents with at least one valid future step count.
        """
        stages = refined.stages or (refined,)
        weights = ([self.config.stage_loss_weight(k) for k in range(len(stages))]
                   if refined.stages else [1.0])
        out: dict[str, Tensor] = {}
        total = None
        for k, (r, w) in enumerate(zip(stages, weights)):
            part = self._stage_loss(r, future, future_mask)
            total = part["total"] * w if total is None else total + part["total"] * w
            if len(stages) > 1:
                out[f"stage{k}"] = part["total"]
            out["reg"], out["cls"] = part["reg"], part["cls"]
        out["total"] = total  # type: ignore[assignment]
        return out

    def _stage_loss(self, refined: Refined, future: Tensor, future_mask: Tensor | None
                    ) -> dict[str, Tensor]:
        p = refined.proposals
        future_mask = check_future("TRNet.loss", refined, future, future_mask)
        assert p.target_mask is not None
        use = p.target_mask & future_mask.bool().any(-1)
        b, n = use.nonzero(as_tuple=True)
        if b.numel() == 0:
            zero = refined.trajectories.sum() * 0.0 + refined.logits.sum() * 0.0
            return {"total": zero, "reg": zero, "cls": zero}
        rot = rotation(torch.where(p.agent_mask, p.headings, 0.0)[b, n])
        o = p.origins[b, n]
        mask = future_mask[b, n].to(refined.trajectories.dtype)  # [T,F]
        gt = to_local(torch.where(future_mask[b, n, :, None], future[b, n], 0.0), o, rot)
        loc = to_local(refined.trajectories[b, n], o, rot)  # [T,M,F,2]
        scale = refined.scales[b, n]
        steps = mask.sum(-1).clamp_min(1)
        ade = ((loc - gt[:, None]).norm(dim=-1) * mask[:, None]).sum(-1) / steps[:, None]
        best = ade.argmin(-1)  # [T]
        ar = torch.arange(b.numel(), device=b.device)
        lb, sb = loc[ar, best], scale[ar, best]  # [T,F,2]
        nll = (torch.log(2 * sb) + (gt - lb).abs() / sb).sum(-1)  # [T,F]
        reg = ((nll * mask).sum(-1) / steps).mean()
        cls = Fn.cross_entropy(refined.logits[b, n], best)
        return {"total": reg + cls, "reg": reg, "cls": cls}

    # --- construction helpers ---------------------------------------------------------------
    def save_pretrained(self, directory: str | Path, provenance: dict | None = None) -> Path:
        """Write ``trnet.safetensors`` and ``trnet_config.json`` into ``directory`` (see
        :mod:`trnet.checkpoint`); ``provenance`` records what the head was trained on."""
        return save_head(self, directory, provenance=provenance)

    @classmethod
    def from_pretrained(cls, directory: str | Path, map_location: str = "cpu") -> TRNet:
        """Load a head written by :meth:`save_pretrained`, strictly: its content hash, its two
        configs and its keys are checked (:func:`trnet.checkpoint.read_head`)."""
        files = read_head(directory, map_location=map_location)
        model = cls(files.config)
        load_strict(model, upgrade_state_dict(files.state), str(Path(directory) / WEIGHTS_NAME))
        return model.to(map_location)

    # --- internals ---------------------------------------------------------------------------
    def target_chunk(self, num_agents: int, num_points: int) -> int | None:
        """How many targets one chunk refines under ``memory_budget_mb`` (``None``: all)."""
        budget = self.config.memory_budget_mb
        if budget is None:
            return None
        per_target = target_bytes(self.config, num_agents, num_points)
        return max(1, int(budget * 2**20 // per_target))

    def _refine_in_chunks(self, stage: RefinementStage, traj: Tensor, scores: Tensor,
                          feats: Tensor, headings: Tensor, am: Tensor, b_idx: Tensor,
                          n_idx: Tensor, o: Tensor, rot: Tensor, scene: SceneContext
                          ) -> tuple[Tensor, Tensor, Tensor]:
        """``stage`` on the ``T`` targets, ``target_chunk`` at a time. Exact: within a stage a
        target's output depends on every agent's input, never on another target's output."""
        T = b_idx.shape[0]
        chunk = self.target_chunk(traj.shape[1], scene.num_points)
        if chunk is None or T <= chunk:
            return stage(traj, scores, feats, headings, am, b_idx, n_idx, o, rot, scene)
        parts = [stage(traj, scores, feats, headings, am, b_idx[i:i + chunk],
                       n_idx[i:i + chunk], o[i:i + chunk], rot[i:i + chunk], scene)
                 for i in range(0, T, chunk)]
        loc, scale, logits = (torch.cat(x, 0) for x in zip(*parts))
        return loc, scale, logits

    def _check_sizes(self, p: Proposals) -> None:
        check_sizes(p, self.config)


def check_sizes(p: Proposals, cfg: Any) -> None:
    """``p``'s D, M and F against a head config's ``feature_dim``, ``num_modes``, ``horizon``."""
    for name, got, want in (("features.shape[-1] (D)", p.feature_dim, cfg.feature_dim),
                            ("trajectories.shape[2] (M)", p.num_modes, cfg.num_modes),
                            ("trajectories.shape[3] (F)", p.horizon, cfg.horizon)):
        if got != want:
            raise ValueError(f"Proposals.{name}: expected {want} (from "
                             f"{type(cfg).__name__}), got {got}")


def zero_padding(trajectories: Tensor, scores: Tensor, features: Tensor, origins: Tensor,
                 headings: Tensor, agent_mask: Tensor) -> tuple[Tensor, ...]:
    """Every padded agent's entries (``agent_mask [B,N]`` false) zeroed, its scores uniform, so
    that padding can never leak into a valid output (it may hold anything, NaN included)."""
    am = agent_mask
    M = trajectories.shape[2]
    return (torch.where(am[..., None, None, None], trajectories, 0.0),
            torch.where(am[..., None], scores, 1.0 / M),
            torch.where(am[..., None, None], features, 0.0),
            torch.where(am[..., None], origins, 0.0), torch.where(am, headings, 0.0))


def scatter_targets(traj: Tensor, scores: Tensor, b: Tensor, n: Tensor, o: Tensor, rot: Tensor,
                    loc: Tensor, scale: Tensor, logits_t: Tensor
                    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The ``T`` targets' refined ``loc`` (their own frames), ``scale`` ``[T,M,F,2]`` and
    ``logits_t`` ``[T,M]`` scattered back into ``[B,N,...]`` trajectories, scales, logits and
    scores; every other agent keeps its proposal (scale 1, ``logits = log(scores)``)."""
    out_traj = traj.clone()
    out_traj[b, n] = to_scene(loc, o, rot)
    out_scale = torch.ones_like(traj)
    out_scale[b, n] = scale
    logits = scores.clamp_min(1e-12).log()
    logits[b, n] = logits_t
    out_scores = scores.clone()
    out_scores[b, n] = logits_t.softmax(-1)
    return out_traj, out_scale, logits, out_scores


def check_future(who: str, refined: Refined, future: Tensor, future_mask: Tensor | None
                 ) -> Tensor:
    """Check ``future [B,N,F,2]`` and ``future_mask [B,N,F]`` against ``refined``; returns the
    mask (all True when ``None``)."""
    B, N, _, F, _ = refined.trajectories.shape
    if future.shape != (B, N, F, 2):
        raise ValueError(f"{who}(future): expected shape {[B, N, F, 2]}, got "
                         f"{list(future.shape)}")
    if future_mask is None:
        return torch.ones(B, N, F, dtype=torch.bool, device=future.device)
    if future_mask.shape != (B, N, F):
        raise ValueError(f"{who}(future_mask): expected shape {[B, N, F]}, got "
                         f"{list(future_mask.shape)}")
    return future_mask


def upgrade_state_dict(state: dict[str, Tensor]) -> dict[str, Tensor]:
    """Heads saved before the cascade kept the one stage's layers at the top level (and the
    concat classifier as ``cls_head.<i>``): map them to ``stages.0.`` (``cls_head.net.<i>``)."""
    if any(k.startswith("stages.") for k in state):
        return state
    out = {}
    for k, v in state.items():
        if k.startswith("cls_head.") and not k.startswith("cls_head.net."):
            k = "cls_head.net." + k[len("cls_head."):]
        out["stages.0." + k] = v
    return out


def num_parameters(module: nn.Module, trainable_only: bool = False) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


__all__ = ["TRNet", "TRNetConfig", "num_parameters", "rotation", "to_local", "to_scene"]
