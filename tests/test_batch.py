"""Windowing, collation, headings, the safetensors store and SkipReport."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from trnet import point_types as pt
from trnet.data.batch import (
    collate,
    crop_polylines,
    cut_window,
    ground_truth,
    headings_from_positions,
)
from trnet.data.scene import AGENT_TYPES, Scene, SkipReport
from trnet.data.store import load_scenes_dir, save_scenes


def make_scene(seed: int, A: int = 5, T: int = 12, current: int = 5, n_poly: int = 3,
               scene_id: str | None = None, offset: float = 1000.0) -> Scene:
    rng = np.random.default_rng(seed)
    pos = (offset + rng.normal(0, 20, (A, 1, 2)) + np.cumsum(rng.normal(0, 1, (A, T, 2)), 1))
    valid = rng.random((A, T)) > 0.2
    valid[0] = True  # the target
    head = rng.uniform(-math.pi, math.pi, (A, T))
    polys = [(offset + rng.normal(0, 30, (1, 2)) + np.cumsum(rng.normal(0, 2, (int(n), 2)), 0))
             .astype(np.float32) for n in rng.integers(1, 8, n_poly)]
    return Scene(
        scene_id=scene_id or f"s{seed}", positions=pos.astype(np.float32),
        headings=head.astype(np.float32), valid=valid,
        agent_ids=[f"a{i}" for i in range(A)],
        agent_types=[AGENT_TYPES[i % len(AGENT_TYPES)] for i in range(A)],
        target_indices=np.array([0], np.int64), current_index=current, dt=0.1,
        map_polylines=polys, map_types=rng.integers(0, pt.NUM_POINT_TYPES, n_poly),
        city="X", meta={"k": [1, 2], "name": "x"})


# --- headings -----------------------------------------------------------------------------------
def reference_headings(p: np.ndarray, v: np.ndarray, c: int, md: float) -> np.ndarray:
    """Brute-force loops implementing the documented rule."""
    A, T = v.shape
    out = np.zeros((A, T))
    for a in range(A):
        raw = [None] * T
        for t in range(T):
            if not v[a, t]:
                continue
            for s in range(t - 1, -1, -1):
                if v[a, s] and np.hypot(*(p[a, t] - p[a, s])) >= md:
                    d = p[a, t] - p[a, s]
                    raw[t] = math.atan2(d[1], d[0])
                    break
        for t in range(T):
            if not v[a, t]:
                continue
            prev = [raw[s] for s in range(t + 1) if raw[s] is not None]
            if prev:
                out[a, t] = prev[-1]
                continue
            nxt = [raw[s] for s in range(t + 1, c + 1) if raw[s] is not None] if t <= c else []
            out[a, t] = nxt[0] if nxt else 0.0
    return out


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 10_000), A=st.integers(1, 4), T=st.integers(2, 15),
       md=st.sampled_from([0.5, 1.0, 3.0]))
def test_headings_match_brute_force(seed: int, A: int, T: int, md: float) -> None:
    rng = np.random.default_rng(seed)
    p = np.cumsum(rng.normal(0, 0.7, (A, T, 2)), axis=1)
    v = rng.random((A, T)) > 0.25
    c = int(rng.integers(0, T))
    got, unknown = headings_from_positions(p, v, c, md)
    want = reference_headings(p, v, c, md)
    np.testing.assert_allclose(got, want, atol=1e-5)
    # unknown: observed now, but never moved by md up to now
    moved = [any(v[a, t] and v[a, s] and np.hypot(*(p[a, t] - p[a, s])) >= md
                 for t in range(c + 1) for s in range(t)) for a in range(A)]
    assert unknown.tolist() == [bool(v[a, c]) and not moved[a] for a in range(A)]
    assert got.dtype == np.float32


def test_headings_straight_line_and_standing_still() -> None:
    T = 10
    p = np.zeros((2, T, 2))
    p[0, :, 0] = np.arange(T) * 1.5  # moving along +y after a turn below
    p[0, :, 1] = 0.0
    p[0, 6:, 0] = p[0, 5, 0]
    p[0, 6:, 1] = np.arange(1, T - 5) * 1.5  # then along +y
    p[1] = 3.0 + np.random.default_rng(0).normal(0, 0.05, (T, 2))  # jitter only
    v = np.ones((2, T), bool)
    h, unknown = headings_from_positions(p, v, current_index=4)
    np.testing.assert_allclose(h[0, :6], 0.0, atol=1e-6)  # step 0 borrows from step 1
    np.testing.assert_allclose(h[0, 7:], math.pi / 2, atol=1e-6)
    assert np.all(h[1] == 0) and unknown.tolist() == [False, True]


def test_headings_never_borrow_from_the_future() -> None:
    p = np.zeros((1, 8, 2))
    p[0, 5:, 1] = [2.0, 4.0, 6.0]  # moves only after the current step 3
    h, unknown = headings_from_positions(p, np.ones((1, 8), bool), current_index=3)
    assert np.all(h[0, :4] == 0) and bool(unknown[0])
    np.testing.assert_allclose(h[0, 5:], math.pi / 2, atol=1e-6)


# --- windows ------------------------------------------------------------------------------------
def test_cut_window_pads_outside_the_scene() -> None:
    s = make_scene(0, T=12, current=3)
    w = cut_window(s, past=6, future=10)
    assert w.num_steps == 16 and w.current_index == 5
    # window step j is scene step j - 2; steps -2, -1 and 12, 13 are padding
    assert not w.valid[:, :2].any() and not w.valid[:, 14:].any()
    np.testing.assert_array_equal(w.positions[:, 2:14], s.positions)
    np.testing.assert_array_equal(w.valid[:, 2:14], s.valid)
    np.testing.assert_array_equal(w.headings[:, 2:14], s.headings)
    w2 = cut_window(s, past=2, future=3, current_index=8)
    np.testing.assert_array_equal(w2.positions, s.positions[:, 7:12])
    with pytest.raises(ValueError, match="current_index"):
        cut_window(s, 2, 3, current_index=12)


# --- collate ------------------------------------------------------------------------------------
def _region(batch, b: int, n: int) -> dict:
    return {"history": batch.history[b, :n], "history_mask": batch.history_mask[b, :n],
            "history_headings": batch.history_headings[b, :n], "future": batch.future[b, :n],
            "future_mask": batch.future_mask[b, :n], "origins": batch.origins[b, :n],
            "headings": batch.headings[b, :n], "agent_mask": batch.agent_mask[b, :n],
            "target_mask": batch.target_mask[b, :n], "agent_types": batch.agent_types[b, :n]}


@pytest.mark.parametrize("seeds", [(1, 2), (3, 4, 5)])
def test_adding_a_scene_leaves_the_first_unchanged(seeds) -> None:
    scenes = [make_scene(s, A=3 + 4 * (i % 2), n_poly=2 + 3 * (i % 2)) for i, s in
              enumerate(seeds)]
    one = collate(scenes[:1], past=4, future=5)
    many = collate(scenes, past=4, future=5)
    n, L = one.num_agents, one.scene.num_points
    for k, v in _region(one, 0, n).items():
        assert torch.equal(v, _region(many, 0, n)[k]), k
    assert torch.equal(one.scene.points[0], many.scene.points[0, :L])
    assert torch.equal(one.scene.point_types[0], many.scene.point_types[0, :L])
    assert not many.scene.point_mask[0, L:].any()
    # padding agents are all zero / False
    assert not many.agent_mask[0, n:].any() and not many.history_mask[0, n:].any()
    assert torch.all(many.history[0, n:] == 0) and torch.all(many.future[0, n:] == 0)
    assert torch.equal(one.offsets[0], many.offsets[0])


def test_offsets_recover_source_coordinates() -> None:
    scenes = [make_scene(s, offset=3000.0 + 500 * s) for s in range(3)]
    b = collate(scenes, past=4, future=5)
    for i, s in enumerate(scenes):
        w = b.windows[i]
        keep = [s.agent_ids.index(a) for a in w.agent_ids]
        src = cut_window(s, 4, 5)
        n = len(keep)
        full = torch.cat([b.history[i, :n], b.future[i, :n]], 1) + b.offsets[i]
        mask = torch.cat([b.history_mask[i, :n], b.future_mask[i, :n]], 1)
        want = torch.from_numpy(src.positions[keep]).double()  # offsets are float64
        assert torch.equal(mask, torch.from_numpy(src.valid[keep]))
        assert torch.allclose(full[mask], want[mask], atol=2e-3)
        # the first target sits at the origin of the batch frame
        t = int(b.target_mask[i].nonzero()[0])
        assert torch.all(b.origins[i, t] == 0)
        assert torch.equal(b.offsets[i], torch.from_numpy(src.positions[0, 3]).double())
        # map points translate the same way
        pts = np.concatenate(s.map_polylines)
        got = (b.scene.points[i][b.scene.point_mask[i]] + b.offsets[i]).numpy()
        np.testing.assert_allclose(got, pts, atol=2e-3)
        np.testing.assert_array_equal(
            b.scene.point_types[i][b.scene.point_mask[i]].numpy(),
            np.repeat(s.map_types, [len(p) for p in s.map_polylines]))


def test_headings_and_origins_come_from_the_current_step() -> None:
    s = make_scene(7)
    b = collate([s], past=6, future=6)
    keep = [s.agent_ids.index(a) for a in b.windows[0].agent_ids]
    np.testing.assert_array_equal(b.headings[0, :len(keep)].numpy(), s.headings[keep, 5])
    assert torch.equal(b.origins, b.history[:, :, -1])
    assert b.agent_types[0, :len(keep)].tolist() == [AGENT_TYPES.index(s.agent_types[k])
                                                     for k in keep]


def test_agents_without_current_step_are_counted() -> None:
    s = make_scene(11, A=6)
    s.valid[:, s.current_index] = [True, False, True, False, False, True]
    b = collate([s, make_scene(12)], past=4, future=3)
    assert b.excluded_agents["no_current_step"][0] == 3
    assert b.agent_mask[0].sum() == 3 and b.windows[0].agent_ids == ["a0", "a2", "a5"]
    assert b.history_mask[0, :3, -1].all()


def test_target_without_current_step_is_an_error() -> None:
    s = make_scene(13, A=4)
    s.target_indices = np.array([0, 2])
    s.valid[2, s.current_index] = False
    with pytest.raises(ValueError, match=r"target 'a2'.*current step"):
        collate([s], past=4, future=3)


def test_max_agents_keeps_targets_and_nearest() -> None:
    s = make_scene(21, A=8)
    s.valid[:, s.current_index] = True
    s.target_indices = np.array([0, 6])
    b = collate([s], past=3, future=2, max_agents=4)
    cur = s.positions[:, s.current_index].astype(np.float64)
    d = np.linalg.norm(cur - cur[0], axis=1)
    others = [i for i in np.argsort(d, kind="stable") if i not in (0, 6)][:2]
    assert b.windows[0].agent_ids == [f"a{i}" for i in sorted([0, 6, *others])]
    assert b.excluded_agents["over_max_agents"] == [4]
    assert b.target_mask[0].sum() == 2
    with pytest.raises(ValueError, match="max_agents"):
        collate([s], past=3, future=2, max_agents=1)


def test_map_radius_crop_and_flatten() -> None:
    s = make_scene(31, n_poly=12)
    b = collate([s], past=4, future=4, map_radius=25.0)
    pts = b.scene.points[0][b.scene.point_mask[0]]
    assert torch.all(pts.norm(dim=-1) <= 25.0 + 1e-4)
    allpts = np.concatenate(s.map_polylines).astype(np.float64) - b.offsets[0].double().numpy()
    assert len(pts) == int((np.linalg.norm(allpts, axis=1) <= 25.0).sum())
    b.scene.validate(1, pt.NUM_POINT_TYPES)


def test_crop_polylines_splits_runs() -> None:
    line = np.stack([np.arange(-5, 6, dtype=np.float32), np.zeros(11, np.float32)], 1)
    bent = np.concatenate([line, line[::-1] + [0, 10]])  # leaves the disc and comes back
    polys, types, ids = crop_polylines([line, bent], np.array([1, 2]), np.zeros(2), 3.0,
                                       ids=["a", "b"])
    assert [len(p) for p in polys] == [7, 7] and types.tolist() == [1, 2] and ids == ["a", "b"]
    polys, types, ids = crop_polylines([bent], np.array([2]), np.array([0.0, 5.0]), 5.0, ["b"])
    assert len(polys) == 2 and ids == ["b", "b"]


def test_ground_truth_and_to() -> None:
    s = make_scene(41)
    b = collate([s], past=4, future=5)
    fut, mask = ground_truth(b)
    assert fut is b.future and torch.equal(mask, b.future_mask)
    _, tmask = ground_truth(b, targets_only=True)
    assert tmask[0, 1:].sum() == 0 and torch.equal(tmask[0, 0], b.future_mask[0, 0])
    moved = b.to("cpu")
    assert torch.equal(moved.history, b.history) and moved.scene_ids == b.scene_ids
    assert moved.batch_size == 1 and moved.num_agents == b.num_agents


def test_collate_errors_name_the_field() -> None:
    s = make_scene(51)
    s.agent_types[1] = "truck"
    with pytest.raises(ValueError, match="agent_types"):
        collate([s], 4, 4)
    s = make_scene(52)
    s.target_indices = np.array([9])
    with pytest.raises(ValueError, match="target_indices"):
        collate([s], 4, 4)
    with pytest.raises(ValueError, match="empty"):
        collate([], 4, 4)


# --- store --------------------------------------------------------------------------------------
def _assert_same(a: Scene, b: Scene) -> None:
    assert a.scene_id == b.scene_id and a.agent_ids == b.agent_ids
    assert a.agent_types == b.agent_types and a.current_index == b.current_index
    assert a.dt == b.dt and a.city == b.city and a.meta == b.meta
    for name in ("positions", "headings", "valid", "target_indices", "map_types"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), name
    assert len(a.map_polylines) == len(b.map_polylines)
    for p, q in zip(a.map_polylines, b.map_polylines):
        assert p.dtype == q.dtype == np.float32 and p.tobytes() == q.tobytes()


def test_store_round_trip_is_bit_exact(tmp_path: Path) -> None:
    scenes = [make_scene(s, A=1 + s % 4, T=5 + s % 3, n_poly=s % 3) for s in range(9)]
    scenes[2].positions[0, 0] = np.float32(np.nextafter(np.float32(1), np.float32(2)))
    scenes[3].city = None
    scenes[4].meta = {"nested": {"a": [1.5, None, True]}, "s": "é"}
    scenes[5].target_indices = np.array([0, 2, 1], np.int64)
    scenes[6].dt = 1 / 3
    save_scenes(scenes, tmp_path / "ds", scenes_per_shard=4)
    files = sorted(p.name for p in (tmp_path / "ds").iterdir())
    assert files == ["index.json", "shard-00000.safetensors", "shard-00001.safetensors",
                     "shard-00002.safetensors"]
    back, report = load_scenes_dir(tmp_path / "ds")
    assert len(back) == len(scenes) == report.kept and report.skipped == 0
    for a, b in zip(scenes, back):
        _assert_same(a, b)


def test_store_refuses_bad_meta_and_overwrite(tmp_path: Path) -> None:
    s = make_scene(0)
    s.meta = {"t": (1, 2)}
    with pytest.raises(ValueError, match=r"meta\['t'\]"):
        save_scenes([s], tmp_path / "a")
    s.meta = {"x": np.float32(1)}
    with pytest.raises(ValueError, match="JSON"):
        save_scenes([s], tmp_path / "b")
    save_scenes([make_scene(1)], tmp_path / "c")
    with pytest.raises(FileExistsError):
        save_scenes([make_scene(2)], tmp_path / "c")
    save_scenes([make_scene(2)], tmp_path / "c", overwrite=True)
    assert load_scenes_dir(tmp_path / "c")[0][0].scene_id == "s2"
    with pytest.raises(FileNotFoundError, match="index.json"):
        load_scenes_dir(tmp_path / "nothing")


def test_store_empty_dataset(tmp_path: Path) -> None:
    save_scenes([], tmp_path / "e")
    assert load_scenes_dir(tmp_path / "e")[0] == []


# --- SkipReport ---------------------------------------------------------------------------------
def test_skip_report_merge_and_coerce() -> None:
    r = SkipReport(kept=2)
    r.add("bad", "f1")
    r.add("bad", "f2")
    r2 = SkipReport.coerce({"kept": 3, "counts": {"bad": 1, "other": 2},
                            "names": {"bad": ["f3"]}})
    r.merge(r2)
    assert r.kept == 5 and r.counts == {"bad": 3, "other": 2} and r.skipped == 5
    assert r.names["bad"] == ["f1", "f2", "f3"]
    assert "bad: 3 (f1, f2, f3)" in r.summary()
    assert SkipReport.coerce(r) is r and SkipReport.coerce(None).kept == 0
