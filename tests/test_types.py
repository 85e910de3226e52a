"""Proposals / SceneContext: padding from per-scene tensors, validation messages, devices, and
the frame check (agent-frame, origin-relative and unrotated trajectories)."""

import math

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from trnet import Proposals, SceneContext
from trnet.model import rotation, to_local


def scene_tensors(n, M=3, F=4, D=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(n, M, F, 2, generator=g), torch.softmax(torch.randn(n, M, generator=g), -1),
            torch.randn(n, M, D, generator=g), torch.randn(n, 2, generator=g),
            torch.randn(n, generator=g))


def test_from_list_pads_and_masks():
    a, b = scene_tensors(2, seed=1), scene_tensors(4, seed=2)
    tm = [torch.tensor([True, False]), torch.tensor([False, True, True, False])]
    p = Proposals.from_list(*zip(a, b), target_mask=tm).validate()
    assert p.trajectories.shape == (2, 4, 3, 4, 2)
    assert p.agent_mask.tolist() == [[True, True, False, False], [True] * 4]
    assert p.target_mask.tolist() == [[True, False, False, False], [False, True, True, False]]
    assert torch.equal(p.trajectories[0, :2], a[0]) and torch.equal(p.features[1], b[2])
    assert torch.allclose(p.scores[0, 2:].sum(-1), torch.ones(2))  # padding is a valid value


def test_scene_context_from_list_and_empty():
    s = SceneContext.from_list([torch.randn(3, 2), torch.randn(0, 2)],
                               [torch.tensor([1, 2, 3]), torch.zeros(0, dtype=torch.long)])
    assert s.points.shape == (2, 3, 2) and s.point_mask.tolist() == [[True] * 3, [False] * 3]
    s.validate(2, 9)
    e = SceneContext.empty(3).validate(3)
    assert e.points.shape == (3, 0, 2)


def test_defaults_and_to():
    p = Proposals(*scene_tensors(3)[:0], *[t[None] for t in scene_tensors(3)])
    assert p.agent_mask.all() and torch.equal(p.target_mask, p.agent_mask)
    q = p.to("cpu")
    assert torch.equal(q.trajectories, p.trajectories)
    assert p.num_modes == 3 and p.horizon == 4 and p.feature_dim == 5


@pytest.mark.parametrize("change,pattern", [
    (dict(scores=torch.full((1, 3, 3), 0.5)), r"Proposals.scores: expected rows summing to 1"),
    (dict(scores=torch.full((1, 3, 3), -1.0)), r"probabilities in \[0, 1\].*softmax"),
    (dict(origins=torch.zeros(1, 3, 3)), r"Proposals.origins: expected shape \[1,3,2\], got "
                                         r"shape \[1, 3, 3\]"),
    (dict(headings=torch.zeros(1, 4)), r"Proposals.headings: expected shape \[1,3\]"),
    (dict(agent_mask=torch.ones(1, 3)), r"Proposals.agent_mask: expected a bool tensor"),
    (dict(target_mask=torch.tensor([[True, True, True]]),
          agent_mask=torch.tensor([[True, True, False]])), r"target_mask.*subset"),
    (dict(features=torch.full((1, 3, 3, 5), float("inf"))), r"Proposals.features.*NaN/inf"),
])
def test_validate_names_field_expected_and_actual(change, pattern):
    p = Proposals(*[t[None] for t in scene_tensors(3)])
    with pytest.raises(ValueError, match=pattern):
        p.replace(**change).validate()


def test_padded_garbage_is_allowed():
    t = [x[None].clone() for x in scene_tensors(3)]
    t[0][0, 2] = float("nan")
    t[1][0, 2] = 7.0
    Proposals(*t, agent_mask=torch.tensor([[True, True, False]])).validate()


# --- the agent-frame check ---------------------------------------------------------------------
# Correct proposals (every agent's trajectories in the scene frame) must pass in any scene frame;
# the same scenes given in each agent's own frame (or only relative to its origin, or not rotated)
# must be refused with the fix, for every agent, targets or not.


def driving_scene(N=6, M=6, F=30, dt=0.1, seed=0, spread=40.0, min_speed=0.0, max_speed=15.0,
                  min_distance=0.0, heading_noise=0.2, reversing=0, history=False,
                  heading_range=(-math.pi, math.pi)):
    """``N`` agents around the scene origin (at least ``min_distance`` from it), each driving
    along its heading at ``min_speed..max_speed`` m/s with ``M`` curving modes (up to 0.5 rad/s
    of turn), the first waypoint ``dt`` after now, a little noise on the start; headings off by
    up to ``heading_noise`` rad (a first stage's estimate). ``reversing`` agents drive
    backwards. With ``history``: 2 s of observed past along the heading. Headings are drawn
    from ``heading_range``."""
    g = torch.Generator().manual_seed(seed)
    r = min_distance + torch.rand(1, N, generator=g) * (spread - min_distance)
    a = torch.rand(1, N, generator=g) * 2 * math.pi
    origins = torch.stack([r * a.cos(), r * a.sin()], -1)
    lo, hi = heading_range
    true_heading = lo + torch.rand(1, N, generator=g) * (hi - lo)
    speed = min_speed + torch.rand(1, N, 1, 1, generator=g) * (max_speed - min_speed)
    sign = torch.ones(1, N, 1, 1)
    sign[:, :reversing] = -1
    turn = (torch.rand(1, N, M, 1, generator=g) * 2 - 1) * 0.5 * dt
    t = torch.arange(1, F + 1, dtype=torch.float32)
    ang = true_heading[..., None, None] + turn * t
    step = torch.stack([ang.cos(), ang.sin()], -1) * (speed * dt * sign)[..., None]
    traj = origins[:, :, None, None] + step.cumsum(3)
    traj = traj + torch.randn(traj.shape, generator=g) * 0.05 * t.sqrt()[:, None]
    headings = true_heading + (torch.rand(1, N, generator=g) * 2 - 1) * heading_noise
    scores = torch.softmax(torch.randn(1, N, M, generator=g), -1)
    kw = {}
    if history:
        back = torch.arange(-19, 1, dtype=torch.float32) * dt  # 2 s, the last one now
        d = torch.stack([true_heading.cos(), true_heading.sin()], -1)[:, :, None]
        kw["history"] = origins[:, :, None] + back[:, None] * (speed[..., 0] * sign[..., 0]
                                                               )[..., None] * d
    tm = torch.zeros(1, N, dtype=torch.bool)
    tm[0, 0] = True
    return Proposals(traj, scores, torch.randn(1, N, M, 4, generator=g), origins, headings,
                     target_mask=tm, **kw)


def rigid_batch(p, angle, shift):
    """The whole batch in another scene frame: rotated by ``angle``, then shifted."""
    c, s = math.cos(angle), math.sin(angle)
    R = torch.tensor([[c, -s], [s, c]], dtype=p.trajectories.dtype)
    move = lambda x: x @ R.T + torch.tensor(shift, dtype=x.dtype)  # noqa: E731
    hist = None if p.history is None else move(p.history)
    return p.replace(trajectories=move(p.trajectories), origins=move(p.origins),
                     headings=(p.headings + angle + math.pi).remainder(2 * math.pi) - math.pi,
                     history=hist)


def own_frames(p):
    """Each agent's trajectories in its own frame (origin at the agent, +x along its heading)."""
    B, N = p.agent_mask.shape
    flat = lambda x: x.flatten(0, 1)  # noqa: E731
    return to_local(flat(p.trajectories), flat(p.origins),
                    rotation(flat(p.headings))).unflatten(0, (B, N))


def wrong_frames(p):
    local = own_frames(p)
    return {"agent frame": local,
            "relative to the origin": p.trajectories - p.origins[:, :, None, None],
            "unrotated": local + p.origins[:, :, None, None]}


def frame_error(p, **kw):
    try:
        p.validate(**kw)
    except ValueError as e:
        return str(e)
    return None


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), N=st.integers(1, 12), M=st.integers(1, 6),
       F=st.integers(2, 30), dt=st.sampled_from([0.1, 0.2, 0.5]),
       spread=st.floats(1.0, 150.0), angle=st.floats(-math.pi, math.pi),
       shift=st.tuples(st.floats(-3000, 3000), st.floats(-3000, 3000)),
       reversing=st.integers(0, 1), history=st.booleans())
def test_correct_scenes_are_never_flagged_in_any_scene_frame(seed, N, M, F, dt, spread, angle,
                                                             shift, reversing, history):
    p = driving_scene(N, M, F, dt, seed, spread, reversing=min(reversing, N),
                      history=history)
    assert frame_error(p) is None
    assert frame_error(rigid_batch(p, angle, shift)) is None


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), N=st.integers(3, 12), F=st.integers(6, 30),
       dt=st.sampled_from([0.1, 0.5]), angle=st.floats(-math.pi, math.pi),
       shift=st.tuples(st.floats(-3000, 3000), st.floats(-3000, 3000)))
def test_agent_frame_versions_of_scenes_with_moving_agents_away_from_the_origin_are_flagged(
        seed, N, F, dt, angle, shift):
    p = rigid_batch(driving_scene(N, 6, F, dt, seed, spread=80.0, min_speed=4.0,
                                  min_distance=25.0), angle, shift)
    for traj in (own_frames(p), p.trajectories - p.origins[:, :, None, None]):
        msg = frame_error(p.replace(trajectories=traj))
        assert msg is not None and "Proposals.trajectories" in msg
        assert "trnet.model.to_scene" in msg


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), N=st.integers(3, 12), history=st.booleans())
def test_unrotated_trajectories_are_flagged_when_agents_head_away_from_plus_x(seed, N, history):
    p = driving_scene(N, 6, 30, 0.1, seed, min_speed=5.0, history=history,
                      heading_range=(0.6 * math.pi, 1.4 * math.pi))  # 108..252 degrees
    msg = frame_error(p.replace(trajectories=wrong_frames(p)["unrotated"]))
    assert msg is not None and "translated but not rotated" in msg
    assert "trnet.model.to_scene" in msg


def test_the_message_names_field_expected_actual_and_the_fix():
    p = driving_scene(8, 6, 30, 0.1, seed=3, min_speed=5.0, min_distance=20.0, spread=60.0)
    msg = frame_error(p.replace(trajectories=own_frames(p)))
    assert msg.startswith("Proposals.trajectories: expected every agent's trajectories in the "
                          "scene frame")
    assert "8 of the 8 agents far enough from the scene origin" in msg
    assert "start at (0, 0) instead of at their origins" in msg
    assert "trnet.model.to_scene(traj, origins, trnet.model.rotation(headings))" in msg
    assert "check_frames=False" in msg
    assert frame_error(p.replace(trajectories=own_frames(p)), check_frames=False) is None
    # the earlier opt-out of the checks on trajectories still opts out, unless asked for
    assert frame_error(p.replace(trajectories=own_frames(p)), max_first_step=None) is None
    assert frame_error(p.replace(trajectories=own_frames(p)), max_first_step=None,
                       check_frames=True) is not None


def test_slow_far_and_placeholder_agents_never_count():
    # one moving agent away from the origin is not enough evidence; standing agents and all-zero
    # rows (a first stage that predicts only its targets) never count at all
    p = driving_scene(1, 6, 30, 0.1, seed=1, min_speed=5.0, min_distance=20.0)
    assert frame_error(p.replace(trajectories=own_frames(p))) is None
    q = driving_scene(6, 6, 30, 0.1, seed=2, max_speed=0.0, min_distance=20.0)  # all standing
    assert frame_error(q.replace(trajectories=wrong_frames(q)["unrotated"])) is None
    z = driving_scene(6, 6, 30, 0.1, seed=2, min_speed=5.0, min_distance=20.0)
    traj = z.trajectories.clone()
    traj[:, 1:] = 0  # placeholders everywhere but the target
    assert frame_error(z.replace(trajectories=traj)) is None


def test_a_single_reversing_agent_or_noisy_heading_is_not_flagged():
    p = driving_scene(5, 6, 30, 0.1, seed=4, min_speed=5.0, reversing=1, heading_noise=0.5)
    assert frame_error(p) is None


def test_history_replaces_a_missing_heading():
    # an adapter without headings (all 0): an unrotated batch is invisible to the headings, but
    # the observed history shows each agent's direction
    p = driving_scene(8, 6, 30, 0.1, seed=5, min_speed=5.0, heading_noise=0.0, history=True)
    bad = p.replace(trajectories=wrong_frames(p)["unrotated"], headings=p.headings * 0)
    assert frame_error(bad.replace(history=None, history_mask=None)) is None
    assert "observed direction" in frame_error(bad)
    assert frame_error(p.replace(headings=p.headings * 0)) is None  # a correct one still passes


def test_history_is_checked_padded_and_moved():
    p = driving_scene(3, 2, 4, 0.1, seed=6, history=True)
    assert p.history_mask.shape == (1, 3, 20) and bool(p.history_mask.all())
    with pytest.raises(ValueError, match=r"Proposals.history: expected shape \[1,3,\*,2\]"):
        p.replace(history=torch.zeros(1, 2, 20, 2), history_mask=None).validate()
    h = p.history.clone()
    h[0, 1, 3] = float("nan")
    with pytest.raises(ValueError, match="Proposals.history: expected finite values"):
        p.replace(history=h).validate()
    m = p.history_mask.clone()
    m[0, 1, 3] = False
    p.replace(history=h, history_mask=m).validate()  # an unobserved step may hold anything
    assert p.to("cpu").history is not None and p.detach().history_mask is not None
    t = [x[0] for x in (p.trajectories, p.scores, p.features, p.origins, p.headings)]
    q = Proposals.from_list(*[[x, x[:2]] for x in t], history=[p.history[0], p.history[0, :2]])
    assert q.history.shape == (2, 3, 20, 2) and q.history_mask is not None
    q.validate()


def _real_av1_checks(scenes, first, singles=4):
    """First-stage proposals on real scenes pass; their wrong-frame versions are refused, in
    batches of 8 and scene by scene; the target's own first-step check alone lets the agent-frame
    version through (the target sits at the batch origin)."""
    counts = {"correct": 0, "agent frame": 0, "relative to the origin": 0, "unrotated": 0}
    with torch.no_grad():
        batches = [scenes[i:i + 8] for i in range(0, len(scenes), 8)]
        batches += [[s] for s in scenes[:singles]]
        for chunk in batches:
            p, _ = first.adapter(first.predictor, first.make_batch(chunk))
            assert float(p.origins[p.target_mask].norm(dim=-1).max()) < 1e-3  # at the origin
            counts["correct"] += frame_error(p) is not None
            for name, traj in wrong_frames(p).items():
                counts[name] += frame_error(p.replace(trajectories=traj)) is not None
            if len(chunk) > 1:
                assert frame_error(p.replace(trajectories=own_frames(p)), check_frames=False) \
                    is None
    return counts, len(batches)


def test_real_av1_hivt_proposals_bundled():
    from pathlib import Path

    import trnet
    from trnet.adapters.hivt import load_first_stage
    from trnet.data.compact import load_compact

    assets = Path(trnet.__file__).parent / "assets"
    scenes, _ = load_compact(assets / "av1" / "heldout.safetensors")
    first = load_first_stage(assets / "hivt" / "first_stage")
    counts, n = _real_av1_checks(scenes[:16], first)
    assert counts["correct"] == 0
    assert counts["agent frame"] == n and counts["relative to the origin"] == n
    assert counts["unrotated"] >= n - 2  # a lone scene may have no agent heading away from +x


def test_real_av1_sequences_from_the_shared_data(shared_data):
    """A small real sample read by trnet/data/av1.py, with the constant-velocity first stage."""
    from trnet.adapters.constant_velocity import load_first_stage
    from trnet.data.av1 import read_av1_dir

    scenes, _ = read_av1_dir(shared_data / "av1", limit=16, progress=False)
    assert len(scenes) == 16
    counts, n = _real_av1_checks(scenes, load_first_stage(None, 20, 30))
    assert counts["correct"] == 0
    assert counts["agent frame"] == n and counts["relative to the origin"] == n
