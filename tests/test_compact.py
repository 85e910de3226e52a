"""The compact single-file scene set (trnet.data.compact): round trip within its stated
precision (float32 offsets from a float64 origin), integrity errors, and the spec."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_batch import make_scene

from trnet.data.compact import load_compact, save_compact
from trnet.data.sources import load_scenes
from trnet.errors import TrnetError


def _assert_close(a, b) -> None:  # type: ignore[no-untyped-def]
    assert (a.scene_id, a.agent_ids, a.agent_types, a.city) == (b.scene_id, b.agent_ids,
                                                               b.agent_types, b.city)
    assert a.current_index == b.current_index and abs(a.dt - b.dt) < 1e-6
    assert np.array_equal(a.valid, b.valid) and np.array_equal(a.target_indices, b.target_indices)
    v = a.valid
    o = b.positions[b.target_indices[0], b.current_index]

    def bound(x):  # float32 rounding of the offset from the origin, per coordinate
        return np.spacing(np.abs(x - o).astype(np.float32)).astype(np.float64) + 1e-12

    assert (np.abs(a.positions[v] - b.positions[v]) <= bound(a.positions[v])).all()
    assert np.array_equal(a.headings[v].astype(np.float32), b.headings[v])  # exact
    assert not b.positions[~v].any() and not b.headings[~v].any()  # unobserved: 0
    assert np.array_equal(a.map_types, b.map_types)
    assert [len(p) for p in a.map_polylines] == [len(p) for p in b.map_polylines]
    for p, q in zip(a.map_polylines, b.map_polylines):
        assert (np.abs(p - q) <= bound(p)).all()


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), offset=st.sampled_from([0.0, 1000.0, 4.5e5]),
       n=st.integers(1, 4))
def test_round_trip_within_quantisation(tmp_path_factory, seed: int, offset: float,
                                        n: int) -> None:
    scenes = [make_scene(seed + k, A=1 + (seed + k) % 4, T=5 + k % 3, current=3, n_poly=k % 3,
                         offset=offset) for k in range(n)]
    scenes[0].meta = {"nested": {"a": [1.5, None, True]}, "s": "é"}
    path = tmp_path_factory.mktemp("c") / "set.safetensors"
    save_compact(scenes, path, attribution="test")
    back, report = load_compact(path)
    assert report.kept == len(scenes) == len(back)
    for a, b in zip(scenes, back):
        _assert_close(a, b)
    assert back[0].meta == scenes[0].meta


def test_same_scenes_give_same_bytes(tmp_path: Path) -> None:
    scenes = [make_scene(s) for s in range(3)]
    save_compact(scenes, tmp_path / "a.safetensors")
    save_compact(scenes, tmp_path / "b.safetensors")
    assert (tmp_path / "a.safetensors").read_bytes() == (tmp_path / "b.safetensors").read_bytes()


def test_non_finite_point_is_refused_naming_the_scene(tmp_path: Path) -> None:
    s = make_scene(0)
    s.map_polylines = [np.array([[np.nan, 0.0]], np.float32)]
    s.map_types = np.array([1], np.int64)
    with pytest.raises(ValueError, match=r"scene 's0' map_polylines: expected finite"):
        save_compact([s], tmp_path / "x.safetensors")
    assert not (tmp_path / "x.safetensors").exists()


def test_far_scenes_keep_their_precision(tmp_path: Path) -> None:
    """City-frame coordinates (AV1: thousands of metres) and points 2 km from the origin."""
    s = make_scene(3, offset=4.5e5)
    s.map_polylines = [np.array([[s.positions[0, 0, 0] + 2000.0, 1.0]], np.float64)]
    s.map_types = np.array([2], np.int64)
    save_compact([s], tmp_path / "far.safetensors")
    _assert_close(s, load_compact(tmp_path / "far.safetensors")[0][0])


def test_flipped_byte_and_foreign_file_are_named(tmp_path: Path) -> None:
    path = tmp_path / "set.safetensors"
    save_compact([make_scene(s) for s in range(2)], path)
    raw = bytearray(path.read_bytes())
    raw[-3] ^= 0x10
    bad = tmp_path / "flipped.safetensors"
    bad.write_bytes(bytes(raw))
    with pytest.raises(TrnetError, match="flipped.safetensors.*hash"):
        load_compact(bad)
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"\x05\x00\x00\x00\x00\x00\x00\x00{}")
    with pytest.raises(TrnetError, match="junk.safetensors"):
        load_compact(junk)


def test_compact_spec_loads_and_limits(tmp_path: Path) -> None:
    path = tmp_path / "set.safetensors"
    save_compact([make_scene(s) for s in range(4)], path)
    scenes, report = load_scenes(f"compact:{path}", limit=2, progress=False)
    assert [s.scene_id for s in scenes] == ["s0", "s1"] and report.kept == 2
