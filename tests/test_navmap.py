"""Argoverse 1 navigation maps: graph -> chains, resampling, grid crop, and AV1 scenes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from helpers import SHARED_DATA, needs_shared

from trnet import point_types as pt
from trnet.data import navmap as nm
from trnet.data.av1 import read_av1_dir, read_av1_file
from trnet.data.navmap import NavMap, parse_map_spec, resample_polyline

MAPS = SHARED_DATA / "av1-navmap"
AV1 = SHARED_DATA / "av1"
needs_maps = needs_shared("av1-navmap", "av1")
SAMPLE = ["1", "2", "3", "100", "1000", "2000", "2973"]


def write_graph(path: Path, xy: list[tuple[float, float]], edges: list[tuple[int, int]]) -> Path:
    adj: list[list[dict]] = [[] for _ in xy]
    for u, v in edges:
        adj[u].append({"id": v})
    path.write_text(json.dumps({"directed": True, "multigraph": False, "graph": [],
                                "nodes": [{"x": x, "y": y, "id": i} for i, (x, y) in
                                          enumerate(xy)],
                                "adjacency": adj}))
    return path


def point_segment_distance(p: np.ndarray, polys: list[np.ndarray]) -> np.ndarray:
    """Brute-force distance of each point in ``p`` [K,2] to the nearest polyline segment."""
    a = np.concatenate([q[:-1] for q in polys if len(q) > 1]).astype(np.float64)
    b = np.concatenate([q[1:] for q in polys if len(q) > 1]).astype(np.float64)
    ab = b - a
    t = np.clip(np.einsum("kij,ij->ki", p[:, None] - a[None], ab)
                / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12), 0, 1)
    closest = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(p[:, None] - closest, axis=-1).min(1)


# --- synthetic graphs ---------------------------------------------------------------------------
def test_two_way_roads_once_and_chains_merge(tmp_path: Path) -> None:
    # 0-1 both ways, 1->2 one way, 2->3, 3->2 both ways: one chain 0-1-2-3;
    # 3 is a junction with 4 and 5 (three chains); 6-7-8-6 a closed loop
    xy = [(0, 0), (10, 0), (20, 0), (30, 0), (30, 10), (40, 0), (100, 100), (110, 100),
          (105, 110)]
    edges = [(0, 1), (1, 0), (1, 2), (2, 3), (3, 2), (3, 4), (5, 3), (6, 7), (7, 8), (8, 6),
             (4, 4)]
    city = NavMap.load(write_graph(tmp_path / "TST.json", xy, edges), spacing=2.5).city("TST")
    assert (city.num_directed_edges, city.num_segments, city.num_two_way,
            city.num_self_loops) == (11, 8, 2, 1)
    ends = sorted((tuple(np.round(p[0])), tuple(np.round(p[-1])), len(p))
                  for p in city.polylines)
    # chain 0..3: 30 m -> 12 steps; 3-4: 10 m -> 4; 3-5: 10 m -> 4; the loop closes on itself
    assert ((0, 0), (30, 0), 13) in ends
    assert ((30, 0), (30, 10), 5) in ends and ((30, 0), (40, 0), 5) in ends
    loop = [p for p in city.polylines if p[0][0] >= 100]
    assert len(loop) == 1 and np.allclose(loop[0][0], loop[0][-1])
    assert len(city.polylines) == 4


def test_resample_polyline_spacing_and_ends() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        p = np.cumsum(rng.normal(0, 5, (int(rng.integers(2, 9)), 2)), 0)
        s = float(rng.uniform(0.5, 4))
        q = resample_polyline(p, s)
        np.testing.assert_allclose(q[0], p[0])
        np.testing.assert_allclose(q[-1], p[-1])
        gaps = np.linalg.norm(np.diff(q, axis=0), axis=1)
        assert gaps.max() <= s + 1e-9
        length = np.linalg.norm(np.diff(p, axis=0), axis=1).sum()
        assert len(q) - 1 == int(np.ceil(length / s - 1e-9))
    assert len(resample_polyline(np.zeros((3, 2)), 1.0)) == 1
    with pytest.raises(ValueError, match="spacing"):
        resample_polyline(np.zeros((2, 2)), 0)


def test_missing_city_and_bad_spec(tmp_path: Path) -> None:
    write_graph(tmp_path / "AAA.json", [(0, 0), (1, 0)], [(0, 1)])
    m = NavMap.load(tmp_path)
    assert m.cities == ["AAA"]
    with pytest.raises(FileNotFoundError, match=r"city 'PIT'.*PIT\.json.*\['AAA'\]"):
        m.city("PIT")
    with pytest.raises(FileNotFoundError, match="city 'PIT'"):
        NavMap.load(tmp_path / "AAA.json").city("PIT")
    with pytest.raises(FileNotFoundError, match="no such"):
        NavMap.load(tmp_path / "nope")
    with pytest.raises(ValueError, match="navmap:MAPDIR"):
        parse_map_spec(f"osm:{tmp_path}")
    assert m.crop((0.5, 0.0), 5.0)[1].tolist() == [pt.ROAD_CENTERLINE]
    (tmp_path / "BAD.json").write_text(json.dumps({"nodes": [{"x": 0, "y": 0, "id": 0}],
                                                   "adjacency": [[{"id": 7}]]}))
    with pytest.raises(ValueError, match="adjacency"):
        m.city("BAD")


# --- the real maps ------------------------------------------------------------------------------
@needs_maps
@pytest.mark.parametrize("city_name", ["MIA", "PIT"])
def test_crop_equals_brute_force_and_respects_radius(city_name: str) -> None:
    city = NavMap.load(MAPS).city(city_name)
    allpts = np.concatenate(city.polylines)
    rng = np.random.default_rng(1)
    for _ in range(8):
        center = allpts[rng.integers(len(allpts))] + rng.normal(0, 40, 2)
        radius = float(rng.choice([30.0, 150.0]))
        polys, types = city.crop(center, radius)
        got = np.concatenate(polys) if polys else np.zeros((0, 2))
        inside = allpts[np.linalg.norm(allpts - center, axis=1) <= radius]  # float64, unrounded
        assert np.all(np.linalg.norm(got - center, axis=1) <= radius + 1e-3)

        def rows(a: np.ndarray) -> np.ndarray:
            return a[np.lexsort((a[:, 1], a[:, 0]))]

        np.testing.assert_array_equal(rows(got), rows(inside))
        assert types.tolist() == [pt.ROAD_CENTERLINE] * len(polys)
        for p in polys:  # cropping keeps the spacing inside each piece
            gaps = np.linalg.norm(np.diff(p.astype(np.float64), axis=0), axis=1)
            assert gaps.size == 0 or gaps.max() <= city.spacing + 1e-3


@needs_maps
@pytest.mark.parametrize("spacing", [2.0, 5.0])
def test_resampled_spacing_on_real_map(spacing: float) -> None:
    city = NavMap.load(MAPS, spacing=spacing).city("MIA")
    gaps = np.concatenate([np.linalg.norm(np.diff(p, axis=0), axis=1) for p in city.polylines])
    assert gaps.max() <= spacing + 1e-6
    assert np.mean(gaps >= 0.5 * spacing) > 0.99  # short only on the rare very short chain


@needs_maps
def test_agent_lies_on_the_cropped_roads() -> None:
    navmap = NavMap.load(MAPS)
    medians = []
    for sid in SAMPLE:
        s = read_av1_file(AV1 / f"{sid}.csv.gz", map=navmap)
        assert s.map_polylines and s.meta["map"] == "navmap"
        assert set(s.map_types.tolist()) == {pt.ROAD_CENTERLINE}
        center = s.positions[0, s.current_index].astype(np.float64)
        pts = np.concatenate(s.map_polylines).astype(np.float64)
        assert np.all(np.linalg.norm(pts - center, axis=1) <= 150.0 + 1e-3)
        medians.append(np.median(point_segment_distance(s.positions[0].astype(np.float64),
                                                        s.map_polylines)))
    assert np.median(medians) < 5.0, medians


@needs_maps
def test_crop_is_deterministic_and_cached() -> None:
    a = read_av1_file(AV1 / "7.csv.gz", map=f"navmap:{MAPS}")
    nm._load_city_cached.cache_clear()
    b = read_av1_file(AV1 / "7.csv.gz", map=MAPS)
    assert len(a.map_polylines) == len(b.map_polylines)
    assert all(np.array_equal(p, q) for p, q in zip(a.map_polylines, b.map_polylines))
    city = NavMap.load(MAPS).city(a.city)
    assert NavMap.load(MAPS).city(a.city) is city  # one load per process


@needs_maps
def test_dir_reader_with_map(tmp_path: Path) -> None:
    scenes, report = read_av1_dir(AV1, map=NavMap.load(MAPS), limit=5, map_radius=60.0)
    assert report.kept == 5 and all(s.map_polylines for s in scenes)
    for s in scenes:
        pts = np.concatenate(s.map_polylines)
        assert np.linalg.norm(pts - s.positions[0, 19], axis=1).max() <= 60.0 + 1e-3
    write_graph(tmp_path / "MIA.json", [(0, 0), (1, 0)], [(0, 1)])
    pit = next(f for f in sorted(AV1.iterdir()) if read_av1_file(f).city == "PIT")
    with pytest.raises(FileNotFoundError, match="city 'PIT'"):
        read_av1_file(pit, map=NavMap.load(tmp_path))
