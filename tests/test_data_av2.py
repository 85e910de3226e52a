"""Argoverse 2 reader (trnet.data.av2) on the shared AV2 scenario."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest
from helpers import SHARED_DATA, needs_shared

from trnet import point_types
from trnet.data import av2 as av2_reader

DATA = SHARED_DATA / "av2" / "forecasting_scenarios"


def test_import_without_av2_gives_install_hint(monkeypatch, tmp_path):
    # every av2 module, also those an earlier test imported (a cached submodule imports anyway)
    for name in [m for m in sys.modules if m == "av2" or m.startswith("av2.")] + ["av2"]:
        monkeypatch.setitem(sys.modules, name, None)
    with pytest.raises(ImportError, match=r"pip install 'trnet\[av2\]'"):
        av2_reader.read_av2_dir(tmp_path)


needs_data = needs_shared("av2/forecasting_scenarios")


@pytest.fixture(scope="module")
def files():
    pytest.importorskip("av2")
    if not DATA.is_dir():
        pytest.skip("../shared/data/av2/forecasting_scenarios not present")
    parquet = min(DATA.rglob("scenario_*.parquet"))
    return parquet, av2_reader.find_map(parquet)


@pytest.fixture(scope="module")
def scene(files):
    scenes, report = av2_reader.read_av2_dir(DATA, progress=False)
    assert report.kept == 1 and report.skipped == 0
    return scenes[0]


@needs_data
def test_tracks_match_the_raw_parquet(scene, files):
    pd = pytest.importorskip("pandas")
    df = pd.read_parquet(files[0])
    assert scene.num_steps == 110 and scene.current_index == 49 and scene.dt == pytest.approx(0.1)
    assert sorted(scene.agent_ids) == sorted(df["track_id"].unique())
    assert int(scene.valid.sum()) == len(df)
    for tid, rows in df.groupby("track_id"):
        a = scene.agent_ids.index(tid)
        t = rows["timestep"].to_numpy()
        assert scene.valid[a].nonzero()[0].tolist() == sorted(t.tolist())
        np.testing.assert_allclose(scene.positions[a, t, 0], rows["position_x"], atol=1e-3)
        np.testing.assert_allclose(scene.positions[a, t, 1], rows["position_y"], atol=1e-3)
        np.testing.assert_allclose(scene.headings[a, t], rows["heading"], atol=1e-6)
        raw = rows["object_type"].iloc[0]
        assert scene.agent_types[a] == av2_reader.TYPE_MAP[raw]
    assert not scene.positions[~scene.valid].any()
    focal = df["focal_track_id"].iloc[0]
    assert [scene.agent_ids[i] for i in scene.target_indices] == [focal]
    assert scene.city == df["city"].iloc[0] and scene.scene_id == df["scenario_id"].iloc[0]
    assert "AV" in scene.agent_ids


@needs_data
def test_map_polylines_match_the_raw_json(scene, files):
    raw = json.loads(files[1].read_text())
    lanes = raw["lane_segments"].values()
    types = scene.map_types
    assert len(types) == len(scene.map_polylines)
    assert (types == point_types.LANE_CENTERLINE).sum() == len(lanes)
    assert (types == point_types.CROSSWALK).sum() == len(raw["pedestrian_crossings"])
    # every lane boundary of the JSON is present exactly once (in either direction)

    def canon(xy: np.ndarray) -> bytes:
        xy = np.round(xy, 2).astype(np.float32)
        return min(xy.tobytes(), xy[::-1].copy().tobytes())

    expected = {canon(np.array([[q["x"], q["y"]] for q in ls[side]]))
                for ls in lanes for side in ("left_lane_boundary", "right_lane_boundary")}
    got = [canon(p) for p, t in zip(scene.map_polylines, types) if t == point_types.LANE_BOUNDARY]
    assert len(got) == len(set(got)) and set(got) == expected
    for p in scene.map_polylines:
        assert p.dtype == np.float32 and p.ndim == 2 and p.shape[1] == 2 and len(p) >= 2


def _distance_to_polylines(points: np.ndarray, polylines: list[np.ndarray]) -> np.ndarray:
    """Brute force: distance of each point to the nearest segment of any polyline."""
    best = np.full(len(points), np.inf)
    for pl in polylines:
        a, b = pl[:-1].astype(np.float64), pl[1:].astype(np.float64)
        ab = b - a
        t = ((points[:, None] - a[None]) * ab[None]).sum(-1) / np.maximum((ab**2).sum(-1), 1e-9)
        proj = a[None] + np.clip(t, 0, 1)[..., None] * ab[None]
        best = np.minimum(best, np.linalg.norm(points[:, None] - proj, axis=-1).min(axis=1))
    return best


@needs_data
def test_focal_track_drives_along_lane_centerlines(scene):
    f = int(scene.target_indices[0])
    centre = [p for p, t in zip(scene.map_polylines, scene.map_types)
              if t == point_types.LANE_CENTERLINE]
    d = _distance_to_polylines(scene.positions[f][scene.valid[f]].astype(np.float64), centre)
    assert np.median(d) < 1.0 and d.max() < 3.0


@needs_data
def test_scored_targets(files):
    scenes, report = av2_reader.read_av2_dir(DATA, targets="scored", progress=False)
    s = scenes[0]
    cats = s.meta["categories"]
    expected = [a for a, c in enumerate(cats) if c == 2 and s.valid[a, s.current_index]]
    assert s.target_indices[0] == cats.index(3)
    assert sorted(s.target_indices[1:].tolist()) == expected
    assert report.counts["scored_track_not_at_current"] == sum(
        1 for a, c in enumerate(cats) if c == 2 and not s.valid[a, s.current_index])


@needs_data
def test_missing_map_is_counted(files, tmp_path):
    parquet = files[0]
    (tmp_path / parquet.name).symlink_to(parquet)  # the scenario without its map
    scenes, report = av2_reader.read_av2_dir(tmp_path, progress=False)
    assert scenes == [] and report.counts["no_map"] == 1 and report.kept == 0
    scenes, report = av2_reader.read_av2_dir(tmp_path, require_map=False, progress=False)
    assert len(scenes) == 1 and scenes[0].map_polylines == [] and len(scenes[0].map_types) == 0
    assert report.counts["map_missing_scene_kept"] == 1


@needs_data
def test_focal_not_at_current_is_counted(files, tmp_path, monkeypatch):
    (tmp_path / files[0].name).symlink_to(files[0])
    (tmp_path / files[1].name).symlink_to(files[1])
    load, static_map = av2_reader._require_av2()

    def load_without_focal_now(path):  # the real scenario, with the focal state at 49 removed
        sc = load(path)
        focal = next(t for t in sc.tracks if t.track_id == sc.focal_track_id)
        focal.object_states = [o for o in focal.object_states if o.timestep != 49]
        return sc

    monkeypatch.setattr(av2_reader, "_require_av2", lambda: (load_without_focal_now, static_map))
    scenes, report = av2_reader.read_av2_dir(tmp_path, progress=False)
    assert scenes == [] and report.counts["focal_not_at_current"] == 1
    assert report.names["focal_not_at_current"] == [str(tmp_path / files[0].name)]
    scenes, report = av2_reader.read_av2_dir(tmp_path, current_index=50, progress=False)
    assert len(scenes) == 1 and scenes[0].current_index == 50
    with pytest.raises(IndexError, match="current_index"):
        av2_reader.read_av2_dir(tmp_path, current_index=110, progress=False)


@needs_data
def test_store_round_trip(scene, tmp_path):
    from trnet.data.store import load_scenes_dir, save_scenes

    save_scenes([scene], tmp_path / "av2")
    loaded = load_scenes_dir(tmp_path / "av2")
    back = (loaded[0] if isinstance(loaded, tuple) else loaded)[0]
    for name in ("positions", "headings", "valid", "target_indices", "map_types"):
        np.testing.assert_array_equal(getattr(back, name), getattr(scene, name))
    assert back.meta == scene.meta and back.agent_types == scene.agent_types


def test_type_map_covers_every_av2_type():
    pytest.importorskip("av2")
    from av2.datasets.motion_forecasting.data_schema import ObjectType

    assert {t.value for t in ObjectType} == set(av2_reader.TYPE_MAP)


@needs_data
def test_cli_converts_to_the_store(scene, tmp_path, capsys):
    import argparse

    from trnet.cli.data import add_data_parser
    from trnet.data.store import load_scenes_dir

    parser = argparse.ArgumentParser(prog="trnet")
    add_data_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["data", "av2", str(DATA), "--out", str(tmp_path / "out"),
                              "--no-progress"])
    assert args.func(args) == 0
    loaded = load_scenes_dir(tmp_path / "out")
    back = (loaded[0] if isinstance(loaded, tuple) else loaded)[0]
    np.testing.assert_array_equal(back.positions, scene.positions)
    assert back.scene_id == scene.scene_id
    (tmp_path / "empty").mkdir()
    args = parser.parse_args(["data", "av2", str(tmp_path / "empty"), "--out",
                              str(tmp_path / "none"), "--no-progress"])
    assert args.func(args) == 1 and not (tmp_path / "none").exists()
    assert "nothing written" in capsys.readouterr().out
