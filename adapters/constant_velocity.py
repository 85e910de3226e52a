"""A constant-velocity first stage: the trivial floor every learned first stage must beat.

No learning. Each agent's velocity is its mean displacement over the last ``window_s`` seconds
of observed steps; its modes roll that velocity forward under a few speed factors and constant
turn rates:

    mode m:  speed  v * speed_factors[m],  heading  psi + yaw_rates[m] * t

The default six modes (straight at 1.0, 0.8 and 1.2 times the speed, left and right turns, and a
slowing mode) were chosen on the AV1 validation split (docs/results.md, "the constant-velocity
floor"). Scores are fixed (``mode_logits``); the per-mode features are kinematic encodings
(speed, the mode's factors, its end point and mid point in the agent's frame, the observed
acceleration and yaw rate), so TRNet wraps it like any other first stage (``--adapter cv``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor, nn

from trnet.adapter import FirstStage
from trnet.data.batch import collate
from trnet.data.scene import Batch
from trnet.types import Proposals

FEATURE_DIM = 16


@dataclass(frozen=True)
class ConstantVelocityConfig:
    past: int = 20
    horizon: int = 30
    dt: float = 0.1  # seconds per step (the scenes' rate)
    window_s: float = 0.5  # seconds of observed steps averaged for the velocity
    speed_factors: tuple[float, ...] = (1.0, 0.8, 1.2, 1.0, 1.0, 0.5)
    yaw_rates: tuple[float, ...] = (0.0, 0.0, 0.0, 0.4, -0.4, 0.0)  # rad/s, CCW positive
    mode_logits: tuple[float, ...] = (1.0, 0.0, 0.0, 0.0, 0.0, -0.5)

    def __post_init__(self) -> None:
        m = len(self.speed_factors)
        if len(self.yaw_rates) != m or len(self.mode_logits) != m:
            raise ValueError(f"ConstantVelocityConfig: speed_factors, yaw_rates and mode_logits "
                             f"must have one value per mode; got {m}, {len(self.yaw_rates)} and "
                             f"{len(self.mode_logits)}")
        if not self.dt > 0:
            raise ValueError(f"ConstantVelocityConfig.dt: expected > 0 seconds, got {self.dt}")
        if not self.window_s > 0:
            raise ValueError(f"ConstantVelocityConfig.window_s: expected > 0 seconds, got "
                             f"{self.window_s}")

    @property
    def window(self) -> int:
        """Steps averaged for the velocity (at least 1)."""
        return max(1, round(self.window_s / self.dt))

    @property
    def num_modes(self) -> int:
        return len(self.speed_factors)


class ConstantVelocity(nn.Module):
    """``forward(batch) -> dict`` with ``trajectories [B,N,M,F,2]`` (scene frame), ``scores
    [B,N,M]`` and ``features [B,N,M,16]``. It has no parameters."""

    def __init__(self, config: ConstantVelocityConfig | None = None) -> None:
        super().__init__()
        self.config = config or ConstantVelocityConfig()

    def kinematics(self, batch: Batch) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Per agent: speed ``[B,N]`` (m/s), direction of motion ``[B,N]`` (rad), acceleration
        and yaw rate over the window ``[B,N]``. An agent seen at one step only keeps its
        heading and speed 0."""
        c = self.config
        hist, hm = batch.history, batch.history_mask  # [B,N,P,2], [B,N,P]
        P = hist.shape[2]
        if c.past != P:
            raise ValueError(f"Batch.history: expected {c.past} past steps "
                             f"(ConstantVelocityConfig.past), got {P}")
        step = hist[:, :, 1:] - hist[:, :, :-1]  # [B,N,P-1,2]
        ok = hm[:, :, 1:] & hm[:, :, :-1]
        w = torch.zeros_like(ok, dtype=hist.dtype)
        w[:, :, -c.window:] = 1.0
        w = w * ok
        n = w.sum(-1)
        vel = (step * w[..., None]).sum(2) / (n[..., None].clamp_min(1) * c.dt)  # [B,N,2]
        speed = vel.norm(dim=-1)
        moving = speed > 0.2
        direction = torch.where(moving, torch.atan2(vel[..., 1], vel[..., 0]), batch.headings)
        # first half of the window against the second: acceleration and yaw rate
        half = max(1, c.window // 2)
        early = torch.zeros_like(w)
        early[:, :, -c.window:-c.window + half] = 1.0
        late = torch.zeros_like(w)
        late[:, :, -half:] = 1.0
        e, la = early * ok, late * ok
        ve = (step * e[..., None]).sum(2) / (e.sum(-1)[..., None].clamp_min(1) * c.dt)
        vl = (step * la[..., None]).sum(2) / (la.sum(-1)[..., None].clamp_min(1) * c.dt)
        span = max(1, c.window - half) * c.dt
        both = (e.sum(-1) > 0) & (la.sum(-1) > 0)
        accel = torch.where(both, (vl.norm(dim=-1) - ve.norm(dim=-1)) / span, 0.0)
        turn = torch.atan2(ve[..., 0] * vl[..., 1] - ve[..., 1] * vl[..., 0],
                           (ve * vl).sum(-1))
        yaw = torch.where(both & moving, turn / span, 0.0)
        return torch.where(moving, speed, 0.0), direction, accel, yaw

    def forward(self, batch: Batch) -> dict[str, Tensor]:
        c = self.config
        speed, direction, accel, yaw = self.kinematics(batch)
        dev = speed.device
        sf = torch.tensor(c.speed_factors, dtype=speed.dtype, device=dev)  # [M]
        yr = torch.tensor(c.yaw_rates, dtype=speed.dtype, device=dev)
        t = torch.arange(1, c.horizon + 1, dtype=speed.dtype, device=dev) * c.dt  # [F]
        # heading at the middle of each step, integrated exactly step by step
        psi = direction[..., None, None] + yr[:, None] * (t - 0.5 * c.dt)  # [B,N,M,F]
        v = speed[..., None, None] * sf[:, None]  # [B,N,M,1]
        disp = torch.stack([psi.cos(), psi.sin()], -1) * (v * c.dt)[..., None]
        local = disp.cumsum(-2)  # relative to the current position, scene axes
        traj = batch.origins[:, :, None, None] + local
        B, N = speed.shape
        scores = torch.tensor(c.mode_logits, dtype=speed.dtype, device=dev).softmax(0)
        scores = scores.expand(B, N, -1).clone()
        # features in the agent's frame of motion
        cos, sin = direction.cos()[..., None, None], direction.sin()[..., None, None]
        fx = local[..., 0] * cos + local[..., 1] * sin
        fy = -local[..., 0] * sin + local[..., 1] * cos
        end, mid = c.horizon - 1, c.horizon // 2 - 1
        M = c.num_modes
        feats = torch.stack([
            (speed / 10.0)[..., None].expand(B, N, M), (accel / 3.0)[..., None].expand(B, N, M),
            yaw[..., None].expand(B, N, M), sf.expand(B, N, M), yr.expand(B, N, M),
            fx[..., end] / 30.0, fy[..., end] / 30.0, fx[..., mid] / 30.0, fy[..., mid] / 30.0,
            (v[..., 0] / 10.0), scores.log(),
            torch.cos(psi[..., end] - direction[..., None]),
            torch.sin(psi[..., end] - direction[..., None]),
            batch.history_mask.float().mean(-1)[..., None].expand(B, N, M),
            torch.cos(direction - batch.headings)[..., None].expand(B, N, M),
            torch.sin(direction - batch.headings)[..., None].expand(B, N, M),
        ], -1)
        am = batch.agent_mask[..., None, None, None]
        return {"trajectories": traj * am, "scores": scores,
                "features": feats * batch.agent_mask[..., None, None]}


class ConstantVelocityAdapter:
    """Adapter protocol for :class:`ConstantVelocity` on a :class:`~trnet.data.Batch`."""

    @staticmethod
    def matches(predictor: nn.Module) -> bool:
        return isinstance(predictor, ConstantVelocity)

    @staticmethod
    def config_hint(predictor: nn.Module) -> dict:
        c = predictor.config  # type: ignore[attr-defined]
        return {"feature_dim": FEATURE_DIM, "num_modes": c.num_modes, "horizon": c.horizon}

    def __call__(self, predictor: nn.Module, batch: Batch):  # type: ignore[no-untyped-def]
        out = predictor(batch)
        am = batch.agent_mask
        p = Proposals(out["trajectories"], out["scores"], out["features"], batch.origins,
                      batch.headings, agent_mask=am, target_mask=batch.target_mask & am)
        return p, batch.scene

    @staticmethod
    def targets(batch: Batch) -> tuple[Tensor, Tensor]:
        return batch.future, batch.future_mask


__all__ = ["ConstantVelocity", "ConstantVelocityAdapter", "ConstantVelocityConfig",
           "FEATURE_DIM"]


def load_first_stage(directory: str | Path | None = None, past: int = 20, future: int = 30,
                     max_agents: int = 64, dt: float = 0.1) -> FirstStage:
    """The constant-velocity floor (``--adapter cv``) for windows of ``past`` and ``future``
    steps of ``dt`` seconds: no weights, so ``directory`` is ignored."""
    cv = ConstantVelocity(ConstantVelocityConfig(past=past, horizon=future, dt=dt))
    return FirstStage(cv, ConstantVelocityAdapter(),
                      lambda scenes: collate(scenes, past, future, max_agents=max_agents))
