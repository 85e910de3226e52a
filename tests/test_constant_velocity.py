"""The constant-velocity floor: exact on constant-velocity and constant-turn motion, equivariant
under rigid motions of the scene, wrappable, and reachable from the CLI as ``--adapter cv``."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from trnet import TRNet, TRNetConfig
from trnet.adapters.constant_velocity import (
    FEATURE_DIM,
    ConstantVelocity,
    ConstantVelocityAdapter,
    ConstantVelocityConfig,
)
from trnet.data.batch import collate
from trnet.data.scene import Scene

P, F = 20, 30


def arc_scene(speed: float, yaw_rate: float, heading: float, x0: float, y0: float,
              extra_agents: int = 2, seed: int = 0) -> Scene:
    """Agent 0 drives at ``speed`` m/s turning at ``yaw_rate`` rad/s (exact arc, sampled at
    10 Hz, heading at mid-step as the model integrates); others wander."""
    T = P + F
    dt = 0.1
    psi = heading + yaw_rate * (np.arange(T) * dt - (P - 1) * dt)  # heading at each step, 0 at now
    steps = np.stack([np.cos(psi[1:] - 0.5 * yaw_rate * dt),
                      np.sin(psi[1:] - 0.5 * yaw_rate * dt)], -1) * speed * dt
    track = np.concatenate([np.zeros((1, 2)), np.cumsum(steps, 0)])
    track = track - track[P - 1] + np.array([x0, y0])
    rng = np.random.default_rng(seed)
    others = [rng.normal(0, 20, 2) + np.array([x0, y0]) + np.cumsum(rng.normal(0, 0.3, (T, 2)), 0)
              for _ in range(extra_agents)]
    pos = np.stack([track, *others]).astype(np.float64)
    head = np.zeros(pos.shape[:2])
    head[0] = psi
    A = pos.shape[0]
    return Scene("arc", pos.astype(np.float32), head.astype(np.float32), np.ones((A, T), bool),
                 [f"a{i}" for i in range(A)], ["vehicle"] * A, np.array([0]), P - 1, dt)


def fde_of_mode(out: dict, batch, m: int) -> float:
    return float((out["trajectories"][0, 0, m, -1] - batch.future[0, 0, -1]).norm())


@settings(max_examples=25, deadline=None)
@given(speed=st.floats(1.0, 25.0), heading=st.floats(-math.pi, math.pi),
       x0=st.floats(-1e3, 1e3), y0=st.floats(-1e3, 1e3))
def test_straight_constant_velocity_is_exact(speed, heading, x0, y0):
    batch = collate([arc_scene(speed, 0.0, heading, x0, y0)], P, F)
    out = ConstantVelocity()(batch)
    assert fde_of_mode(out, batch, 0) < 1e-3 * max(1.0, speed)  # mode 0: factor 1, no turn
    s = out["scores"][0, 0]
    assert torch.allclose(s.sum(), torch.tensor(1.0, dtype=s.dtype))
    assert int(s.argmax()) == 0


@pytest.mark.parametrize("yaw", [0.4, -0.4])
def test_constant_turn_mode_is_exact(yaw):
    cfg = ConstantVelocityConfig(window_s=0.1)  # the last step's velocity: heading at mid-step
    batch = collate([arc_scene(10.0, yaw, 0.3, 5.0, -7.0)], P, F)
    out = ConstantVelocity(cfg)(batch)
    mode = cfg.yaw_rates.index(yaw)
    # the window's velocity points half a step behind "now": the arc is off by that rotation
    assert fde_of_mode(out, batch, mode) < 10.0 * 3.0 * abs(yaw) * 0.05 + 1e-3
    assert fde_of_mode(out, batch, mode) < 0.2 * fde_of_mode(out, batch, 0)


@settings(max_examples=15, deadline=None)
@given(angle=st.floats(-math.pi, math.pi), dx=st.floats(-500, 500), dy=st.floats(-500, 500),
       seed=st.integers(0, 1000))
def test_rigid_motion_equivariance(angle, dx, dy, seed):
    scene = arc_scene(8.0, 0.1, 1.0, 0.0, 0.0, seed=seed)
    c, s = math.cos(angle), math.sin(angle)
    R = np.array([[c, -s], [s, c]])
    moved = Scene(**{**scene.__dict__})
    # kept in float64, as the readers keep large coordinates: rounding the moved positions to
    # float32 (steps of 3e-5 m at 500 m) would perturb the slow agents' yaw rates by ~1e-2
    moved.positions = scene.positions.astype(np.float64) @ R.T + [dx, dy]
    moved.headings = scene.headings + angle
    a, b = collate([scene], P, F), collate([moved], P, F)
    oa, ob = ConstantVelocity()(a), ConstantVelocity()(b)
    ta = oa["trajectories"] + a.offsets[:, None, None, None]
    tb = ob["trajectories"] + b.offsets[:, None, None, None]
    Rt = torch.tensor(R, dtype=ta.dtype)
    am = a.agent_mask[0]
    assert torch.allclose((ta @ Rt.T + torch.tensor([dx, dy], dtype=ta.dtype))[0, am],
                          tb[0, am], atol=2e-2)
    assert torch.allclose(oa["features"], ob["features"], atol=2e-3)
    assert torch.equal(oa["scores"], ob["scores"])


def test_config_errors_name_the_fields():
    with pytest.raises(ValueError, match="yaw_rates"):
        ConstantVelocityConfig(speed_factors=(1.0, 0.5), yaw_rates=(0.0,), mode_logits=(0.0, 0.0))
    with pytest.raises(ValueError, match="window_s"):
        ConstantVelocityConfig(window_s=0)
    with pytest.raises(ValueError, match="dt"):
        ConstantVelocityConfig(dt=0.0)
    assert ConstantVelocityConfig(dt=0.5).window == 1 and ConstantVelocityConfig().window == 5


def test_wrap_and_train_a_head_on_it():
    scenes = [arc_scene(5.0 + i, 0.05 * i, 0.2 * i, 3.0 * i, 0.0, seed=i) for i in range(4)]
    batch = collate(scenes, P, F)
    cv = ConstantVelocity()
    assert ConstantVelocityAdapter.matches(cv)
    model = TRNet.wrap(cv, config=TRNetConfig(feature_dim=FEATURE_DIM, num_modes=6, horizon=F,
                                              use_tqsa=False))
    refined = model(batch)
    assert refined.trajectories.shape == (4, batch.num_agents, 6, F, 2)
    loss = model.loss(refined, future=batch.future, future_mask=batch.future_mask)["total"]
    loss.backward()
    grads = [p.grad for p in model.trnet.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    assert sum(p.numel() for p in cv.parameters()) == 0


def test_cli_eval_adapter_cv(tmp_path, capsys):
    from trnet import cli
    from trnet.data.store import save_scenes

    scenes = [arc_scene(5.0 + i, 0.0, 0.1 * i, 10.0 * i, 0.0, seed=i) for i in range(6)]
    for i, s in enumerate(scenes):
        s.scene_id = str(i)
    save_scenes(scenes, tmp_path / "store")
    out = tmp_path / "cv.json"
    rc = cli.main(["eval", "--adapter", "cv", "--data", f"scenes:{tmp_path / 'store'}",
                   "--json", str(out)])
    text = capsys.readouterr().out
    assert rc == 0 and "first stage" in text and "refined" not in text
    import json

    result = json.loads(out.read_text())
    assert result["refined"] is None
    assert result["first_stage"]["minFDE"] < 1e-2  # straight constant-velocity targets


def test_cli_takes_your_own_first_stage_as_an_import_path(tmp_path, capsys, monkeypatch):
    """``--adapter MODULE:CALLABLE`` in ``trnet cache`` and ``trnet eval``, here with the floor
    wrapped as a user's module."""
    import json
    import sys

    from trnet import cli
    from trnet.data.store import save_scenes
    from trnet.io.cache import ProposalCache

    (tmp_path / "my_first_stage.py").write_text(
        "from trnet.adapters.constant_velocity import load_first_stage\n"
        "def make(weights_dir):\n"
        "    assert weights_dir is None\n"
        "    return load_first_stage(None, 20, 30)\n"
        "def wrong(weights_dir):\n"
        "    return 42\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    scenes = [arc_scene(5.0 + i, 0.0, 0.1 * i, 10.0 * i, 0.0, seed=i) for i in range(6)]
    for i, s in enumerate(scenes):
        s.scene_id = str(i)
    save_scenes(scenes, tmp_path / "store")
    data = f"scenes:{tmp_path / 'store'}"
    assert cli.main(["cache", "--adapter", "my_first_stage:make", "--data", data,
                     "--out", str(tmp_path / "cache")]) == 0
    assert len(ProposalCache(tmp_path / "cache")) == 6
    assert cli.main(["eval", "--adapter", "my_first_stage:make", "--data", data,
                     "--json", str(tmp_path / "r.json")]) == 0
    assert json.loads((tmp_path / "r.json").read_text())["first_stage"]["minFDE"] < 1e-2
    capsys.readouterr()
    assert cli.main(["eval", "--adapter", "my_first_stage:nope", "--data", data]) != 0
    assert "cannot import 'nope'" in capsys.readouterr().err
    sys.modules.pop("my_first_stage", None)
    with pytest.raises(TypeError, match="FirstStage"):
        cli.main(["eval", "--adapter", "my_first_stage:wrong", "--data", data])
