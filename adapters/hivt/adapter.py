"""``HiVTAdapter``: HiVT (the official LightningModule or the port) as a trnet first stage.

``adapter(predictor, batch) -> (Proposals, SceneContext)``. ``batch`` is either

* a trnet :class:`~trnet.data.scene.Batch`: HiVT's inputs are built from it
  (:func:`~trnet.adapters.hivt.builder.build_from_batch`) in the batch frame, and everything
  comes back in the batch's own ``[B,N]`` layout and frame; or
* HiVT's own inputs: a mapping or a PyG ``TemporalData``/``Batch`` with the official fields
  (from :func:`~trnet.adapters.hivt.builder.build_scenes` or the official dataset). The scene
  frame is then the source frame translated by ``origin`` (no rotation): a HiVT position ``p``
  of scene ``b`` is ``p @ R(theta_b)^T`` there. Agents are padded per scene by ``slot`` (or
  their order in the scene).

Per-mode features are the output of ``decoder.aggr_embed`` ``[M,N,D]``, captured by a forward
hook that is removed after the call. The predictor always gets a private deep copy of the
inputs, so an official ``forward`` that rotates ``data.y`` in place and writes ``rotate_mat``
into ``data`` never touches the caller's batch.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from trnet.adapters.hivt.builder import (
    DEFAULT_LANE_TYPES,
    build_from_batch,
    padded_layout,
    to_padded,
)
from trnet.adapters.hivt.graph import rotation_matrices
from trnet.adapters.hivt.inputs import get_field
from trnet.adapters.hivt.loss import hivt_training_loss
from trnet.point_types import LANE_CENTERLINE
from trnet.types import Proposals, SceneContext


class HiVTInputs(dict):
    """A plain dict of HiVT fields that also allows attribute access (``data.y``,
    ``data.num_nodes``), which is what the official ``forward`` uses."""

    def __getattr__(self, name: str) -> Any:
        try:
            return self[name]
        except KeyError:
            raise AttributeError(name) from None

    def __setattr__(self, name: str, value: Any) -> None:
        self[name] = value


def is_trnet_batch(batch: Any) -> bool:
    return all(hasattr(batch, a) for a in ("history", "history_mask", "agent_mask", "scene"))


def _as_dict(data: Any) -> dict[str, Any]:
    if isinstance(data, Mapping):
        return dict(data)
    to_dict = getattr(data, "to_dict", None)
    if callable(to_dict):
        return dict(to_dict())
    keys = getattr(data, "keys", None)
    names = keys() if callable(keys) else keys
    if names is None:
        raise TypeError(f"HiVTAdapter: expected a trnet Batch, a mapping of HiVT fields or a PyG "
                        f"TemporalData, got {type(data).__name__}")
    return {k: data[k] for k in names}


def _clone(value: Any) -> Any:
    if isinstance(value, Tensor):
        return value.clone()
    return copy.deepcopy(value)


class HiVTAdapter:
    """Adapter for HiVT-shaped predictors (see the module docstring).

    Args:
        lane_types: map point types used as lanes when building from a trnet Batch.
        targets: ``"auto"`` (a trnet Batch's ``target_mask``; else ``target_nodes`` or
            ``agent_index`` of HiVT inputs), or ``"all"`` (every agent observed now).
        with_loss: report HiVT's own loss in ``Proposals.first_stage_loss`` when the predictor
            is in training mode and the ground truth is there.
    """

    def __init__(self, lane_types: tuple[int, ...] = DEFAULT_LANE_TYPES, targets: str = "auto",
                 with_loss: bool = True) -> None:
        if targets not in ("auto", "all"):
            raise ValueError(f"HiVTAdapter(targets): expected 'auto' or 'all', got {targets!r}")
        self.lane_types = tuple(lane_types)
        self.target_rule = targets
        self.with_loss = with_loss
        self.last_report: dict[str, int] = {}
        self.last_loss: dict[str, Tensor] = {}  # HiVT's loss parts of the last training call

    # --- detection and sizes -----------------------------------------------------------------
    @classmethod
    def matches(cls, predictor: Any) -> bool:
        """True for modules shaped like HiVT: ``local_encoder``, ``global_interactor`` and a
        ``decoder`` with ``aggr_embed`` (the official module and the port)."""
        decoder = getattr(predictor, "decoder", None)
        return (isinstance(predictor, nn.Module) and hasattr(predictor, "local_encoder")
                and hasattr(predictor, "global_interactor")
                and isinstance(getattr(decoder, "aggr_embed", None), nn.Module))

    def config_hint(self, predictor: nn.Module) -> dict[str, int]:
        """``feature_dim``, ``num_modes`` and ``horizon`` read off the decoder."""
        dec = predictor.decoder
        first = dec.aggr_embed[0] if isinstance(dec.aggr_embed, nn.Sequential) else None
        D = getattr(first, "out_features", None) or dec.hidden_size
        return {"feature_dim": int(D), "num_modes": int(dec.num_modes),
                "horizon": int(dec.future_steps)}

    @staticmethod
    def _sizes(predictor: nn.Module) -> tuple[int, int, float]:
        T = int(getattr(predictor, "historical_steps", 20))
        H = int(getattr(predictor, "future_steps", predictor.decoder.future_steps))
        drop = getattr(getattr(predictor, "local_encoder", None), "drop_edge", None)
        radius = getattr(drop, "max_distance", None)
        return T, H, float(radius) if radius is not None else math.inf

    # --- inputs ------------------------------------------------------------------------------
    def inputs(self, predictor: nn.Module, batch: Any) -> HiVTInputs:
        """A fresh copy of HiVT's input fields for ``batch`` (never the caller's tensors)."""
        T, H, radius = self._sizes(predictor)
        if is_trnet_batch(batch):
            fields = build_from_batch(batch, T, H, radius, self.lane_types)
            self.last_report = dict(fields.get("report", {}))
            return HiVTInputs(fields)  # freshly built: shares nothing with the batch
        self.last_report = {}
        return HiVTInputs({k: _clone(v) for k, v in _as_dict(batch).items()})

    # --- the call ----------------------------------------------------------------------------
    def __call__(self, predictor: nn.Module, batch: Any) -> tuple[Proposals, SceneContext]:
        """``predictor`` may be wrapped in ``DistributedDataParallel``: it is called as given
        (so that DDP sees the forward) and read through ``.module``."""
        net = predictor.module if isinstance(predictor, nn.parallel.DistributedDataParallel) \
            else predictor
        T, _, _ = self._sizes(net)
        inp = self.inputs(net, batch)
        run_copy = HiVTInputs({k: _clone(v) for k, v in inp.items()})
        captured: list[Tensor] = []
        handle = net.decoder.aggr_embed.register_forward_hook(
            lambda _m, _i, out: captured.append(out))
        try:
            y_hat, pi = predictor(run_copy)
        finally:
            handle.remove()
        if not captured:
            raise RuntimeError("HiVTAdapter: decoder.aggr_embed was not called by the forward")
        rotate = bool(getattr(net, "rotate", True))
        proposals = self._proposals(inp, y_hat, pi, captured[-1], T, batch, rotate)
        if self.with_loss and predictor.training and get_field(inp, "y") is not None:
            loss = hivt_training_loss(inp, y_hat, pi, T, rotate)
            self.last_loss = loss  # its parts and their counts (data-parallel training)
            proposals = proposals.replace(first_stage_loss=loss["total"])
        return proposals, self._scene(inp, batch, T)

    @staticmethod
    def _scene_theta(inp: Mapping[str, Any]) -> Tensor:
        """``[B]`` each scene's ``theta`` (0 when absent)."""
        _, _, B, _ = padded_layout(inp)
        theta = get_field(inp, "theta")
        device = inp["x"].device
        theta = (torch.zeros(B, device=device) if theta is None
                 else torch.as_tensor(theta, device=device).float().view(-1))
        if theta.numel() == 1 and B > 1:
            theta = theta.expand(B)
        if theta.numel() != B:
            raise ValueError(f"HiVT input 'theta': expected one angle per scene ({B}), got "
                             f"{theta.numel()}")
        return theta

    @staticmethod
    def _scene_offset(inp: Mapping[str, Any]) -> Tensor:
        """``[B,2]`` the translation added after rotating back (``scene_offset``; 0 when
        absent: the scene frame of HiVT inputs is their source frame translated by ``origin``)."""
        _, _, B, _ = padded_layout(inp)
        off = get_field(inp, "scene_offset")
        x = inp["x"]
        return x.new_zeros(B, 2) if off is None else off.to(x).view(B, 2)

    def _proposals(self, inp: HiVTInputs, y_hat: Tensor, pi: Tensor, features: Tensor, T: int,
                   batch: Any, agent_frames: bool) -> Proposals:
        """Everything into the scene frame: a HiVT-frame row vector ``p`` of scene ``b`` is
        ``p @ R(theta_b)^T`` there; an agent-frame one is ``p @ R(rotate_angle)^T + now``."""
        bidx, slot, B, n_pad = padded_layout(inp)
        theta_n = self._scene_theta(inp)[bidx]
        scene_rot = rotation_matrices(theta_n)
        now = inp["positions"][:, T - 1]
        loc = y_hat[..., :2].permute(1, 0, 2, 3)  # [N,M,H,2]
        if agent_frames:
            loc = torch.einsum("nmhc,ndc->nmhd", loc, rotation_matrices(inp["rotate_angles"]))
        loc = loc + now[:, None, None, :]
        offset = self._scene_offset(inp)[bidx]
        traj = torch.einsum("nmhc,ndc->nmhd", loc, scene_rot) + offset[:, None, None, :]
        origins = torch.einsum("nc,ndc->nd", now, scene_rot) + offset
        headings = _wrap(inp["rotate_angles"] + theta_n)
        observed_now = ~inp["padding_mask"][:, T - 1]
        agent_mask = to_padded(observed_now, bidx, slot, B, n_pad, False)
        if is_trnet_batch(batch):
            target_mask = batch.target_mask.to(agent_mask.device) & agent_mask
        else:
            target_mask = agent_mask & self._native_targets(inp, bidx, slot, B, n_pad)
        M = pi.shape[1]
        scores = F.softmax(pi, dim=-1)
        return Proposals(
            trajectories=to_padded(traj, bidx, slot, B, n_pad),
            scores=to_padded(scores, bidx, slot, B, n_pad, 1.0 / M),
            features=to_padded(features.transpose(0, 1), bidx, slot, B, n_pad),
            origins=to_padded(origins, bidx, slot, B, n_pad),
            headings=to_padded(headings, bidx, slot, B, n_pad),
            agent_mask=agent_mask,
            target_mask=target_mask,
        )

    def _native_targets(self, inp: Mapping[str, Any], bidx: Tensor, slot: Tensor, B: int,
                        n_pad: int) -> Tensor:
        N = bidx.shape[0]
        if self.target_rule == "all":
            return torch.ones(B, n_pad, dtype=torch.bool, device=bidx.device)
        nodes = get_field(inp, "target_nodes")
        if nodes is None:
            nodes = get_field(inp, "agent_index")
        if nodes is None:
            return torch.ones(B, n_pad, dtype=torch.bool, device=bidx.device)
        nodes = torch.as_tensor(nodes, device=bidx.device).long().view(-1)
        nodes = nodes[nodes >= 0]
        flag = torch.zeros(N, dtype=torch.bool, device=bidx.device)
        flag[nodes] = True
        return to_padded(flag, bidx, slot, B, n_pad, False)

    # --- map points --------------------------------------------------------------------------
    def _scene(self, inp: HiVTInputs, batch: Any, T: int) -> SceneContext:
        if is_trnet_batch(batch):
            return batch.scene
        bidx, _, B, _ = padded_layout(inp)
        now = inp["positions"][:, T - 1]
        pts, types, scene_of = _lane_points(inp, bidx, now)
        if pts.shape[0] == 0:
            return SceneContext.empty(B, device=now.device, dtype=now.dtype)
        scene_rot = rotation_matrices(self._scene_theta(inp))[scene_of]
        pts = torch.einsum("lc,ldc->ld", pts, scene_rot) + self._scene_offset(inp)[scene_of]
        return SceneContext.from_list([pts[scene_of == b] for b in range(B)],
                                      [types[scene_of == b] for b in range(B)])

    # --- ground truth ------------------------------------------------------------------------
    def targets(self, batch: Any, predictor: nn.Module | None = None) -> tuple[Tensor, Tensor]:
        """The ground-truth future ``[B,N,F,2]`` and its mask ``[B,N,F]``, in the same frame
        and layout as the proposals."""
        if is_trnet_batch(batch):
            return batch.future, batch.future_mask & batch.agent_mask[:, :, None]
        inp = HiVTInputs(_as_dict(batch))
        T = int(getattr(predictor, "historical_steps", 20)) if predictor is not None else (
            int(inp["x"].shape[1]))
        y = get_field(inp, "y")
        if y is None:
            raise ValueError("HiVTAdapter.targets: the batch has no 'y' (ground-truth future)")
        bidx, slot, B, n_pad = padded_layout(inp)
        scene_rot = rotation_matrices(self._scene_theta(inp)[bidx])
        now = inp["positions"][:, T - 1]
        fut = torch.einsum("nhc,ndc->nhd", y + now[:, None, :], scene_rot)
        fut = fut + self._scene_offset(inp)[bidx][:, None, :]
        mask = ~inp["padding_mask"][:, T:]
        return to_padded(fut, bidx, slot, B, n_pad), to_padded(mask, bidx, slot, B, n_pad, False)


def _lane_points(inp: Mapping[str, Any], bidx: Tensor, now: Tensor) -> tuple[Tensor, Tensor,
                                                                              Tensor]:
    """Lane vector start points in the HiVT frame, their point types and scenes. Taken from
    ``lane_positions`` when the builder stored them, else recovered from the lane-agent edges
    (``start = lane_actor_vectors + agent position``; vectors without an edge have no known
    position and are left out)."""
    la = get_field(inp, "lane_actor_index")
    lv = get_field(inp, "lane_vectors")
    if lv is None or la is None or lv.shape[0] == 0:
        empty = now.new_zeros(0, 2)
        none = torch.zeros(0, dtype=torch.long, device=now.device)
        return empty, none, none.clone()
    L = lv.shape[0]
    la = la.long()
    scene_of = torch.full((L,), -1, dtype=torch.long, device=now.device)
    scene_of[la[0]] = bidx[la[1]]
    pos = get_field(inp, "lane_positions")
    if pos is None:
        pos = now.new_zeros(L, 2)
        pos[la[0]] = get_field(inp, "lane_actor_vectors") + now[la[1]]
    lane_batch = get_field(inp, "lane_batch")
    if lane_batch is not None:
        scene_of = lane_batch.long()
    types = get_field(inp, "lane_types")
    types = (torch.full((L,), LANE_CENTERLINE, dtype=torch.long, device=now.device)
             if types is None else types.long())
    keep = scene_of >= 0
    return pos[keep], types[keep], scene_of[keep]


def _wrap(a: Tensor) -> Tensor:
    return torch.atan2(torch.sin(a), torch.cos(a))
