"""Export a TRNet head for deployment: a ``torch.export`` program (``.pt2``) and an ONNX file.

    trnet export --head DIR --out FILE [--preset av1|nuscenes] [--tube-k K] [--group-k G]

The exported graph is :class:`DeployableHead`: the head in the dense mode (:mod:`trnet.dense`)
with plain tensors in and out, every agent slot refined and the non-targets passed through by
``target_mask``, so that no shape depends on the data. Batch ``B``, agents ``N`` and map points
``L`` are dynamic; ``M``, ``F``, ``D`` and the caps are fixed by the head. ``docs/deploy.md``
describes the inputs and outputs.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from trnet.model import TRNet, rotation, to_scene
from trnet.types import Proposals, SceneContext

INPUT_NAMES = ("trajectories", "scores", "features", "origins", "headings", "agent_mask",
               "target_mask", "points", "point_types", "point_mask")
OUTPUT_NAMES = ("refined_trajectories", "scales", "logits", "refined_scores")
# Dense-mode caps per dataset, from the tube and group sizes measured on real data (deploy.md).
PRESETS: dict[str, dict[str, int]] = {
    "av1": {"tube_k": 64, "group_k": 48, "tube_candidates": 128},
    "nuscenes": {"tube_k": 64, "group_k": 64, "tube_candidates": 1024},
}


class DeployableHead(nn.Module):
    """A TRNet head as one static-shape function of plain tensors (see :data:`INPUT_NAMES`).

    ``forward(trajectories [B,N,M,F,2], scores [B,N,M], features [B,N,M,D], origins [B,N,2],
    headings [B,N], agent_mask [B,N], target_mask [B,N], points [B,L,2], point_types [B,L],
    point_mask [B,L])`` -> ``(refined_trajectories [B,N,M,F,2], scales [B,N,M,F,2], logits
    [B,N,M], refined_scores [B,N,M])``: the last stage's :class:`~trnet.types.Refined` fields.
    """

    def __init__(self, head: TRNet, **caps: Any) -> None:
        super().__init__()
        cfg = dataclasses.replace(head.config, attention="dense", memory_budget_mb=None, **caps)
        self.head = TRNet(cfg)
        self.head.load_state_dict(head.state_dict(), strict=True)
        self.eval()

    @property
    def config(self):  # type: ignore[no-untyped-def]
        return self.head.config

    def forward(self, trajectories: Tensor, scores: Tensor, features: Tensor, origins: Tensor,
                headings: Tensor, agent_mask: Tensor, target_mask: Tensor, points: Tensor,
                point_types: Tensor, point_mask: Tensor) -> tuple[Tensor, ...]:
        B, N, M, F, _ = trajectories.shape
        am = agent_mask
        target = target_mask & am
        traj = torch.where(am[..., None, None, None], trajectories, 0.0)
        scores = torch.where(am[..., None], scores, 1.0 / M)
        feats = torch.where(am[..., None, None], features, 0.0)
        origins = torch.where(am[..., None], origins, 0.0)
        headings = torch.where(am, headings, 0.0)
        scene = SceneContext(points, point_types, point_mask)
        b_idx = torch.arange(B, device=traj.device)[:, None].expand(B, N).reshape(-1)
        n_idx = torch.arange(N, device=traj.device)[None].expand(B, N).reshape(-1)
        o, rot = origins.reshape(-1, 2), rotation(headings.reshape(-1))  # every slot, [B*N]
        sel = target[..., None, None, None]
        for k, stage in enumerate(self.head.stages):
            loc, scale, logits_t = stage(traj, scores, feats, headings, am, b_idx, n_idx, o, rot,
                                         scene, attention="dense")
            refined = to_scene(loc, o, rot).reshape(B, N, M, F, 2)
            logits = torch.where(target[..., None], logits_t.reshape(B, N, M),
                                 scores.clamp_min(1e-12).log())
            traj = torch.where(sel, refined, traj)
            out_scale = torch.where(sel, scale.reshape(B, N, M, F, 2), 1.0)
            scores = torch.where(target[..., None], logits.softmax(-1), scores)
        return traj, out_scale, logits, scores


def graph_inputs(p: Proposals, scene: SceneContext | None = None) -> tuple[Tensor, ...]:
    """The graph's inputs, in :data:`INPUT_NAMES` order, from TRNet's own types (float32
    positions, int64 point types, bool masks)."""
    assert p.agent_mask is not None and p.target_mask is not None
    if scene is None:
        scene = SceneContext.empty(p.batch_size, p.trajectories.device)
    f = torch.float32
    return (p.trajectories.to(f), p.scores.to(f), p.features.to(f), p.origins.to(f),
            p.headings.to(f), p.agent_mask.bool(), p.target_mask.bool(), scene.points.to(f),
            scene.point_types.long(), scene.point_mask.bool())


def example_inputs(head: TRNet | DeployableHead, B: int = 2, N: int = 5, L: int = 64,
                   seed: int = 0) -> tuple[Tensor, ...]:
    """Random inputs of the head's sizes (for tracing; none of the sizes may be 0 or 1)."""
    from trnet.bench import av_like_proposals, random_scene

    cfg = head.config
    p = av_like_proposals(B, N, cfg.num_modes, cfg.horizon, cfg.feature_dim, seed=seed,
                          extent=40.0)
    s = random_scene(B, L, seed=seed + 1, extent=60.0)
    s = SceneContext(s.points, s.point_types % cfg.num_point_types, s.point_mask)
    # distinct tensors: torch.export would merge aliased inputs (target_mask is agent_mask)
    return tuple(t.clone() for t in graph_inputs(p, s))


def dynamic_shapes() -> dict[str, dict[int, Any]]:
    batch = torch.export.Dim("batch", min=1, max=4096)
    agents = torch.export.Dim("agents", min=1, max=4096)
    points = torch.export.Dim("points", min=1, max=1_000_000)
    per_agent = {0: batch, 1: agents}
    return {"trajectories": per_agent, "scores": per_agent, "features": per_agent,
            "origins": per_agent, "headings": per_agent, "agent_mask": per_agent,
            "target_mask": per_agent, "points": {0: batch, 1: points},
            "point_types": {0: batch, 1: points}, "point_mask": {0: batch, 1: points}}


def export_program(module: DeployableHead, path: str | Path) -> Path:
    """``torch.export`` the module with dynamic batch, agents and points; save it to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with torch.no_grad():
        program = torch.export.export(module, example_inputs(module),
                                      dynamic_shapes=dynamic_shapes())
    torch.export.save(program, str(path))
    return path


def export_onnx(module: DeployableHead, path: str | Path) -> Path:
    """The same graph as ONNX (the dynamo exporter; needs ``onnxscript``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with torch.no_grad():
        onnx_program = torch.onnx.export(
            module, example_inputs(module), dynamo=True, input_names=list(INPUT_NAMES),
            output_names=list(OUTPUT_NAMES), dynamic_shapes=dynamic_shapes(), verbose=False)
    assert onnx_program is not None
    onnx_program.save(str(path))
    return path


def export(head: TRNet | str | Path, out: str | Path, onnx: bool = True,
           preset: str | None = None, **caps: Any) -> dict[str, Path]:
    """Write ``out`` as a ``.pt2`` program and (with ``onnx``) the ONNX file beside it.

    Args:
        head: a :class:`~trnet.TRNet` or a folder written by ``save_pretrained``.
        out: ``FILE.pt2`` (or any name; ``.pt2`` and ``.onnx`` are put on it).
        preset: dense-mode caps of :data:`PRESETS` (``"av1"``, ``"nuscenes"``); default the
            head's own ``tube_k``, ``group_k``, ``tube_candidates``.
        caps: overrides of those (``tube_k=...``).

    Returns ``{"program": path, "onnx": path}``.
    """
    if not isinstance(head, TRNet):
        head = TRNet.from_pretrained(head)
    if preset is not None and preset not in PRESETS:
        raise ValueError(f"export(preset): expected one of {sorted(PRESETS)}, got {preset!r}")
    caps = {**(PRESETS[preset] if preset else {}),
            **{k: v for k, v in caps.items() if v is not None}}
    module = DeployableHead(head, **caps)
    out = Path(out)
    stem = out.with_suffix("") if out.suffix in (".pt2", ".onnx") else out
    paths = {"program": export_program(module, stem.with_name(stem.name + ".pt2"))}
    if onnx:
        paths["onnx"] = export_onnx(module, stem.with_name(stem.name + ".onnx"))
    return paths


def load_program(path: str | Path) -> nn.Module:
    """A saved ``.pt2`` program as a callable module (:data:`INPUT_NAMES` order)."""
    return torch.export.load(str(path)).module()


class OnnxHead:
    """An ONNX file run by onnxruntime (the ``deploy`` extra), one CPU thread by default."""

    def __init__(self, path: str | Path, threads: int = 1) -> None:
        try:
            import onnxruntime as ort
        except ImportError as e:
            raise ImportError("onnxruntime is not installed: pip install 'trnet[deploy]'") from e
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        self.session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])

    def __call__(self, *inputs: Tensor) -> tuple[Tensor, ...]:
        feed = {name: x.detach().cpu().numpy() for name, x in zip(INPUT_NAMES, inputs)}
        return tuple(torch.from_numpy(y) for y in self.session.run(list(OUTPUT_NAMES), feed))
