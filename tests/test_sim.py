"""highway-env scene generator (trnet.data.sim) and ``trnet data sim``."""

from __future__ import annotations

import argparse
import json
import math
import sys

import numpy as np
import pytest

from trnet import point_types
from trnet.data import sim

PAST, FUTURE = 5, 10  # short windows keep the tests fast; the defaults are 20 / 30


def _needs_highway_env():
    return pytest.importorskip("highway_env")


@pytest.fixture(scope="module")
def scenes():
    _needs_highway_env()
    return sim.generate(3, seed=0, past=PAST, future=FUTURE, progress=False)


def _arrays(s):
    return [s.positions, s.headings, s.valid, s.target_indices, *s.map_polylines, s.map_types]


def _same(a, b) -> bool:
    return (a.scene_id == b.scene_id and a.agent_ids == b.agent_ids
            and len(a.map_polylines) == len(b.map_polylines)
            and all(np.array_equal(x, y) for x, y in zip(_arrays(a), _arrays(b))))


def test_import_without_highway_env_gives_install_hint(monkeypatch):
    monkeypatch.setitem(sys.modules, "highway_env", None)
    with pytest.raises(ImportError, match=r"pip install 'trnet\[sim\]'"):
        sim.make_env("merge")


def test_shapes_validity_and_contract(scenes):
    assert [s.city for s in scenes] == ["intersection", "roundabout", "merge"]
    for s in scenes:
        A, T = s.num_agents, PAST + FUTURE
        assert s.positions.shape == (A, T, 2) and s.positions.dtype == np.float32
        assert s.headings.shape == (A, T) and s.headings.dtype == np.float32
        assert s.valid.shape == (A, T) and s.valid.dtype == bool
        assert s.current_index == PAST - 1 and s.dt == pytest.approx(0.1)
        assert A >= 5, "expected several interacting vehicles"
        assert len(set(s.agent_ids)) == A and s.agent_types == ["vehicle"] * A
        assert s.valid.any(axis=1).all(), "every agent is observed at least once"
        assert not s.positions[~s.valid].any() and not s.headings[~s.valid].any()
        assert np.all(np.abs(s.headings) <= math.pi + 1e-6)
        t = s.target_indices
        assert t.dtype == np.int64 and t.size >= 1
        assert s.valid[t].all()
        assert not {s.agent_ids[i] for i in t} & set(s.meta["crashed"])
        assert (s.map_types == point_types.LANE_CENTERLINE).all()
        assert len(s.map_polylines) == len(s.map_types) == len(s.meta["lane_ids"])
        assert json.loads(json.dumps(s.meta)) == s.meta


def test_same_seed_identical_different_seed_different(scenes):
    again = sim.generate(3, seed=0, past=PAST, future=FUTURE, progress=False)
    assert all(_same(a, b) for a, b in zip(scenes, again))
    other = sim.generate(3, seed=1, past=PAST, future=FUTURE, progress=False)
    for a, b in zip(scenes, other):
        assert a.scene_id != b.scene_id
        assert a.positions.shape != b.positions.shape or not np.array_equal(a.positions,
                                                                            b.positions)


def test_scene_depends_only_on_seed_env_and_episode(scenes, monkeypatch):
    # the merge scene must not depend on the other envs run before it in the process:
    # intersection-v0 rewrites IDMVehicle class attributes at reset (here: other values still)
    from highway_env.vehicle.behavior import IDMVehicle

    for name, value in (("DISTANCE_WANTED", 9.0), ("COMFORT_ACC_MAX", 4.0),
                        ("COMFORT_ACC_MIN", -2.0)):
        monkeypatch.setattr(IDMVehicle, name, value)
    alone = sim.generate(1, seed=0, envs=("merge",), past=PAST, future=FUTURE, progress=False)
    assert _same(alone[0], scenes[2])
    prefix = sim.generate(2, seed=0, envs=("merge",), past=PAST, future=FUTURE, progress=False)
    assert _same(prefix[0], scenes[2]) and prefix[1].scene_id == "sim-merge-s0-e1"


def test_vehicles_lie_on_the_sampled_lanes(scenes):
    for s in scenes:
        pts = np.concatenate(s.map_polylines)
        ok = np.array([a not in s.meta["crashed"] for a in s.agent_ids])
        p = s.positions[ok][s.valid[ok]]
        d = np.sqrt(((p[:, None] - pts[None]) ** 2).sum(-1)).min(axis=1)
        # lane half-width 2 m (lane changes) + half the 2 m spacing
        assert d.max() < 3.0, (s.city, float(d.max()))


def test_headings_follow_the_motion(scenes):
    for s in scenes:
        t = s.target_indices
        step = np.diff(s.positions[t], axis=1)
        moving = np.linalg.norm(step, axis=-1) > 0.2
        motion = np.arctan2(step[..., 1], step[..., 0])
        err = np.abs(np.angle(np.exp(1j * (motion - s.headings[t][:, :-1]))))[moving]
        assert np.median(err) < 0.1


def test_record_step_is_a_tenth_of_a_second():
    _needs_highway_env()
    env = sim.make_env("merge", substeps=2)
    reset_seed, rng = sim.episode_seeds(0, "merge", 0)
    env.reset(seed=reset_seed)
    ep = sim._Episode(env, sim.TRAFFIC["merge"], rng, substeps=2, ego="idm")
    ratios = []
    for _ in range(10):
        before = {ep.agent_id(v): (v.position.copy(), v.speed) for v in ep.road.vehicles}
        ep.step()
        for v in ep.road.vehicles:
            k = ep.agent_id(v)
            if k in before and not v.crashed and v.speed > 5:
                dist = np.linalg.norm(v.position - before[k][0])
                ratios.append(dist / (0.5 * (v.speed + before[k][1])))
    env.close()
    assert len(ratios) > 20
    assert np.median(ratios) == pytest.approx(0.1, rel=0.02)


def test_select_targets_rule():
    pos = np.zeros((4, 3, 2), np.float32)
    pos[:, :, 0] = [[0, 1, 2], [0, 1, 2], [0, 1, 2], [0, 0.5, 1]]
    valid = np.ones((4, 3), bool)
    valid[1, 0] = False  # appears late
    crashed = np.zeros((4, 3), bool)
    crashed[2, 2] = True  # crashes in the window
    # agent 3 travels 1 m: a target at min_travel 1, not at 2
    assert sim.select_targets(pos, valid, crashed, 2.0).tolist() == [0]
    assert sim.select_targets(pos, valid, crashed, 1.0).tolist() == [0, 3]


def test_sample_lanes_spacing_and_ends():
    _needs_highway_env()
    env = sim.make_env("roundabout")
    env.reset(seed=0)
    net = env.unwrapped.road.network
    polys, ids = sim.sample_lanes(net, spacing=1.5)
    lanes = list(net.lanes_dict().values())
    assert len(polys) == len(lanes) == len(ids)
    for p, lane in zip(polys, lanes):
        assert np.allclose(p[0], lane.position(0, 0), atol=1e-4)
        assert np.allclose(p[-1], lane.position(lane.length, 0), atol=1e-3)
        seg = np.linalg.norm(np.diff(p, axis=0), axis=-1)
        assert seg.max() <= 1.5 + 1e-3
    env.close()


def test_options_are_checked():
    with pytest.raises(ValueError, match="envs"):
        sim.generate(1, envs=("highway",), progress=False)
    with pytest.raises(ValueError, match="ego"):
        sim.SimOptions(ego="rl")
    with pytest.raises(ValueError, match="past/future"):
        sim.SimOptions(past=0)


def _run_cli(argv):
    from trnet.cli.data import add_data_parser

    parser = argparse.ArgumentParser(prog="trnet")
    add_data_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


def test_cli_writes_a_dataset_that_reads_back(tmp_path, scenes, capsys):
    out = tmp_path / "sim"
    argv = ["data", "sim", "--scenes", "2", "--out", str(out), "--seed", "0", "--envs",
            "intersection", "roundabout", "--past", str(PAST), "--future", str(FUTURE),
            "--no-progress"]
    assert _run_cli(argv) == 0
    assert "wrote 2 scenes" in capsys.readouterr().out
    back, report = sim.load_sim_dir(out)
    assert report.kept == 2 and report.skipped == 0
    assert _same(back[0], scenes[0]) and _same(back[1], scenes[1])
    assert back[0].meta == scenes[0].meta
    with pytest.raises(FileExistsError):
        _run_cli(argv)

    # windows: a shorter window is cut around the current step, a longer one is counted
    cut, report = sim.load_sim_dir(out, past=3, future=4)
    assert report.kept == 2 and cut[0].num_steps == 7 and cut[0].current_index == 2
    np.testing.assert_array_equal(cut[0].positions, scenes[0].positions[:, PAST - 3:PAST + 4])
    none, report = sim.load_sim_dir(out, past=PAST + 1)
    assert none == [] and report.counts["window_too_short"] == 2

    # the generic source spec reaches the same reader
    from trnet.data.sources import load_scenes

    via_spec, report = load_scenes(f"sim:{out}", past=PAST, future=FUTURE, progress=False)
    assert report.kept == 2 and _same(via_spec[0], scenes[0])


@pytest.mark.slow
def test_default_windows_are_five_seconds_with_several_targets():
    _needs_highway_env()
    for s in sim.generate(3, seed=0, progress=False):
        assert s.num_steps == 50 and s.current_index == 19
        assert len(s.target_indices) >= 3 and s.num_agents >= 6
