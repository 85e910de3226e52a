"""The built-in first stage: a small multi-modal predictor that trains on CPU in minutes.

It is the embedded default for the demo and the tests, and an example of a first stage behind
the adapter protocol. It does not try to be HiVT. Every agent works in its own frame:

    history [P,2] (+mask) --MLP-->                         a [N,d]
    a attends to neighbours within ``radius`` (rel. position, heading, their a)   -> a
    a attends to map points within ``radius`` (rel. position, type)               -> a
    a + mode embeddings --MLP--> per-mode features [M,d] -> trajectories [M,F,2] (Laplace loc and
    scale, agent frame) and mode logits

Its loss is the WTA Laplace NLL plus cross-entropy, like TRNet's.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as Fn
from einops import rearrange
from torch import Tensor, nn

from trnet.adapter import FirstStage
from trnet.data.batch import collate
from trnet.data.scene import Batch
from trnet.frames import rotation, to_local, to_scene
from trnet.io.checkpoint import atomic_write_text, load_strict, load_tensors, save_tensors
from trnet.model.attention import GatedCrossAttention, mlp
from trnet.point_types import NUM_POINT_TYPES
from trnet.types import Proposals, SceneContext


@dataclass
class BaselineConfig:
    """Sizes of the built-in predictor. ``past``/``horizon`` in steps, ``radius`` in metres."""

    past: int = 20
    horizon: int = 30
    num_modes: int = 6
    d_model: int = 64
    num_heads: int = 4
    radius: float = 50.0
    use_map: bool = True
    num_point_types: int = NUM_POINT_TYPES
    dropout: float = 0.1
    max_map_points: int = 256  # per agent: nearest points kept for map attention


class BaselinePredictor(nn.Module):
    """``forward(batch: trnet.data.Batch) -> dict`` with ``loc``/``scale`` ``[B,N,M,F,2]`` (agent
    frame), ``logits [B,N,M]`` and ``features [B,N,M,d]``."""

    def __init__(self, config: BaselineConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or BaselineConfig()
        d = cfg.d_model
        self.hist_embed = mlp(3 * cfg.past, d, d)
        self.nbr_embed = mlp(4, d, d)
        self.nbr_attn = GatedCrossAttention(d, cfg.num_heads, cfg.dropout)
        if cfg.use_map:
            self.pt_embed = nn.Linear(3, d)
            self.pt_type = nn.Embedding(cfg.num_point_types, d)
            self.map_attn = GatedCrossAttention(d, cfg.num_heads, cfg.dropout)
        self.mode_embed = nn.Parameter(torch.randn(cfg.num_modes, d) * 0.1)
        self.mode_mlp = mlp(d, 2 * d, d)
        self.traj_head = mlp(d, 2 * d, 4 * cfg.horizon)
        self.score_head = mlp(d, d, 1)

    def forward(self, batch: Batch) -> dict[str, Tensor]:
        cfg = self.config
        B, N, P, _ = batch.history.shape
        if cfg.past != P:
            raise ValueError(f"Batch.history: expected {cfg.past} past steps (BaselineConfig.past),"
                             f" got {P}")
        am = batch.agent_mask
        b_idx, n_idx = am.nonzero(as_tuple=True)  # every valid agent  [A]
        o, rot = batch.origins[b_idx, n_idx], rotation(batch.headings[b_idx, n_idx])
        hmask = batch.history_mask[b_idx, n_idx]
        hist = to_local(batch.history[b_idx, n_idx], o, rot) * hmask[..., None]
        a = self.hist_embed(torch.cat([hist / 10.0, hmask[..., None].float()], -1).flatten(1))

        # neighbours within radius (edges between valid agents of the same scene)
        slot = torch.full((B, N), -1, dtype=torch.long, device=am.device)
        slot[b_idx, n_idx] = torch.arange(b_idx.numel(), device=am.device)
        dist = torch.cdist(batch.origins, batch.origins)  # [B,N,N]
        near = am[:, :, None] & am[:, None] & (dist < cfg.radius)
        near &= ~torch.eye(N, dtype=torch.bool, device=am.device)
        eb, ei, ej = near.nonzero(as_tuple=True)
        qi, kj = slot[eb, ei], slot[eb, ej]
        rel = to_local(batch.origins[eb, ej], o[qi], rot[qi]) / cfg.radius
        dh = batch.headings[eb, ej] - batch.headings[eb, ei]
        kv = a[kj] + self.nbr_embed(torch.stack([rel[:, 0], rel[:, 1], dh.cos(), dh.sin()], -1))
        a = self.nbr_attn(a, kv, kv, qi)

        if cfg.use_map and batch.scene.num_points:
            a = self._map(a, batch.scene, b_idx, o, rot)

        m = a[:, None] + self.mode_embed  # [A,M,d]
        feats = self.mode_mlp(m)
        out = rearrange(self.traj_head(feats), "a m (f c) -> a m f c", c=4)
        loc = out[..., :2].cumsum(2)  # predicted as per-step displacements
        scale = Fn.elu(out[..., 2:]) + 1.0 + 1e-3
        logits = self.score_head(feats).squeeze(-1)

        M, F, d = cfg.num_modes, cfg.horizon, cfg.d_model

        def full(*shape: int) -> Tensor:
            return a.new_zeros(B, N, *shape)

        res = {"loc": full(M, F, 2), "scale": full(M, F, 2).fill_(1.0), "logits": full(M),
               "features": full(M, d)}
        res["loc"][b_idx, n_idx] = loc
        res["scale"][b_idx, n_idx] = scale
        res["logits"][b_idx, n_idx] = logits
        res["features"][b_idx, n_idx] = feats
        return res

    def _map(self, a: Tensor, scene: SceneContext, b_idx: Tensor, o: Tensor, rot: Tensor
             ) -> Tensor:
        """Each agent attends to its ``max_map_points`` nearest map points within radius."""
        cfg = self.config
        pts, pm = scene.points[b_idx], scene.point_mask[b_idx]  # [A,L,2]
        d = (pts - o[:, None]).norm(dim=-1).masked_fill(~pm, float("inf"))
        k = min(cfg.max_map_points, d.shape[1])
        dk, ik = d.topk(k, dim=1, largest=False)  # [A,k]
        ok = dk < cfg.radius
        qa, kk = ok.nonzero(as_tuple=True)
        li = ik[qa, kk]
        rel = to_local(pts[qa, li], o[qa], rot[qa]) / cfg.radius
        kv = self.pt_embed(torch.cat([rel, dk[qa, kk, None] / cfg.radius], -1)) + self.pt_type(
            scene.point_types[b_idx[qa], li])
        return self.map_attn(a, kv, kv, qa)

    # --- loss and weights --------------------------------------------------------------------
    def loss(self, out: dict[str, Tensor], batch: Batch) -> Tensor:
        """WTA Laplace NLL + CE over the agents with a valid future (all agents train)."""
        fm = batch.future_mask & batch.agent_mask[:, :, None]
        use = fm.any(-1)
        b, n = use.nonzero(as_tuple=True)
        gt = to_local(batch.future[b, n], batch.origins[b, n], rotation(batch.headings[b, n]))
        mask = fm[b, n].float()
        loc, scale = out["loc"][b, n], out["scale"][b, n]
        steps = mask.sum(-1).clamp_min(1)
        ade = ((loc - gt[:, None]).norm(dim=-1) * mask[:, None]).sum(-1) / steps[:, None]
        best = ade.argmin(-1)
        ar = torch.arange(b.numel(), device=b.device)
        nll = (torch.log(2 * scale[ar, best]) + (gt - loc[ar, best]).abs() / scale[ar, best])
        reg = ((nll.sum(-1) * mask).sum(-1) / steps).mean()
        return reg + Fn.cross_entropy(out["logits"][b, n], best)

    def save(self, directory: str | Path) -> Path:
        directory = Path(directory)
        atomic_write_text(directory / "baseline_config.json",
                          __import__("json").dumps(asdict(self.config), indent=2) + "\n")
        save_tensors(directory / "baseline.safetensors", self.state_dict(),
                     metadata={"format": "trnet-baseline"})
        return directory

    @classmethod
    def load(cls, directory: str | Path) -> BaselinePredictor:
        import json

        directory = Path(directory)
        path = directory / "baseline_config.json"
        if not path.is_file():
            raise FileNotFoundError(f"{path}: built-in predictor config not found")
        model = cls(BaselineConfig(**json.loads(path.read_text())))
        load_strict(model, load_tensors(directory / "baseline.safetensors"),
                    str(directory / "baseline.safetensors"))
        return model

    def trnet_adapter(self) -> BaselineAdapter:
        return BaselineAdapter()


class BaselineAdapter:
    """Adapter protocol for :class:`BaselinePredictor` on a :class:`~trnet.data.Batch`."""

    @staticmethod
    def matches(predictor: nn.Module) -> bool:
        return isinstance(predictor, BaselinePredictor)

    @staticmethod
    def config_hint(predictor: nn.Module) -> dict | None:
        c = predictor.config  # type: ignore[attr-defined]
        return {"feature_dim": c.d_model, "num_modes": c.num_modes, "horizon": c.horizon}

    def __call__(self, predictor: nn.Module, batch: Batch) -> tuple[Proposals, SceneContext]:
        out = predictor(batch)
        am = batch.agent_mask
        b, n = am.nonzero(as_tuple=True)
        traj = torch.zeros_like(out["loc"])
        traj[b, n] = to_scene(out["loc"][b, n], batch.origins[b, n],
                              rotation(batch.headings[b, n]))
        p = Proposals(traj, out["logits"].softmax(-1), out["features"], batch.origins,
                      batch.headings, agent_mask=am, target_mask=batch.target_mask & am)
        if predictor.training:
            p = p.replace(first_stage_loss=predictor.loss(out, batch))
        return p, batch.scene

    @staticmethod
    def targets(batch: Batch) -> tuple[Tensor, Tensor]:
        return batch.future, batch.future_mask


def load_first_stage(directory: str | Path | None = None, predictor: nn.Module | None = None,
                     past: int = 20, future: int = 30, max_agents: int = 64) -> FirstStage:
    """The built-in predictor from its weights folder (``--adapter baseline``)."""
    pred: Any = predictor if predictor is not None else BaselinePredictor.load(directory)  # type: ignore[arg-type]
    c = pred.config
    return FirstStage(pred, BaselineAdapter(),
                      lambda scenes: collate(scenes, c.past, c.horizon, max_agents=max_agents))
