"""The Argoverse 1 CSV reader, source specs and the deterministic split."""

from __future__ import annotations

import csv
import gzip
import math
import sys
import types
from pathlib import Path

import numpy as np
import pytest
from helpers import SHARED_DATA, needs_shared

from trnet.data.av1 import (
    HEADER,
    AV1FormatError,
    SceneSkipped,
    list_av1_files,
    natural_key,
    read_av1_dir,
    read_av1_file,
)
from trnet.data.batch import collate
from trnet.data.scene import Scene, SkipReport
from trnet.data.sources import AV1_SPLIT, load_scenes, parse_spec, split_scenes
from trnet.data.store import save_scenes

AV1 = SHARED_DATA / "av1"
needs_av1 = needs_shared("av1")
SAMPLE = ["1", "2", "100", "2973"]


def synthetic_rows(n_steps: int = 50, agent_missing: tuple[int, ...] = (), n_others: int = 2,
                   t0: float = 315971499.0) -> list[list[str]]:
    """A plausible AV1 table: AGENT along +x, AV along +y, OTHERS standing still."""
    rows = []
    for k in range(n_steps):
        t = f"{t0 + 0.1 * k + (0.05 if k > 30 else 0):.7f}"
        if k not in agent_missing:
            rows.append([t, "agent-id", "AGENT", f"{100 + 1.2 * k}", "200.0", "MIA"])
        rows.append([t, "av-id", "AV", "90.0", f"{150 + 0.9 * k}", "MIA"])
        for o in range(n_others):
            if k % 7 != 3 + o:  # gaps, but observed at the current step 19
                rows.append([t, f"o{o}", "OTHERS", f"{50.0 + o}", "60.0", "MIA"])
    return rows


def write_csv(path: Path, rows: list[list[str]], header: list[str] | None = None,
              gz: bool = False) -> Path:
    header = list(HEADER) if header is None else header
    text = ",".join(header) + "\n" + "".join(",".join(r) + "\n" for r in rows)
    if gz:
        path.write_bytes(gzip.compress(text.encode()))
    else:
        path.write_text(text)
    return path


# --- real files ---------------------------------------------------------------------------------
@needs_av1
@pytest.mark.parametrize("sid", SAMPLE)
def test_real_file_matches_a_plain_csv_parse(sid: str) -> None:
    path = AV1 / f"{sid}.csv.gz"
    s = read_av1_file(path)
    with gzip.open(path, "rt", newline="") as fh:
        rows = list(csv.DictReader(fh))
    times = sorted({float(r["TIMESTAMP"]) for r in rows})
    assert len(times) == 50 and s.num_steps == 50 and s.current_index == 19 and s.dt == 0.1
    assert s.meta["timestamps"] == times
    agent = {r["TRACK_ID"] for r in rows if r["OBJECT_TYPE"] == "AGENT"}
    assert s.agent_ids[0] in agent and s.target_indices.tolist() == [0]
    assert s.meta["object_types"][0] == "AGENT"
    assert set(s.agent_ids) == {r["TRACK_ID"] for r in rows}
    assert s.agent_types == ["vehicle"] * s.num_agents
    assert s.city == rows[0]["CITY_NAME"]
    assert int(s.valid.sum()) == len(rows) and s.valid[0].all()
    slot = {a: i for i, a in enumerate(s.agent_ids)}
    step = {t: k for k, t in enumerate(times)}
    for r in rows:
        a, k = slot[r["TRACK_ID"]], step[float(r["TIMESTAMP"])]
        assert s.valid[a, k]
        np.testing.assert_array_equal(s.positions[a, k],  # float64: nothing rounded
                                      np.float64([float(r["X"]), float(r["Y"])]))
    # types: AGENT, then AV, then OTHERS
    order = s.meta["object_types"]
    assert order == sorted(order, key=["AGENT", "AV", "OTHERS"].index)


@needs_av1
def test_real_agent_heading_follows_its_motion() -> None:
    errs = []
    for sid in SAMPLE:
        s = read_av1_file(AV1 / f"{sid}.csv.gz")
        p = s.positions[0].astype(np.float64)
        d = p[19] - p[14]
        if np.hypot(*d) > 2.0:  # clearly moving
            err = (s.headings[0, 19] - math.atan2(d[1], d[0]) + math.pi) % (2 * math.pi) - math.pi
            errs.append(abs(err))
    assert errs and max(errs) < 0.5


@needs_av1
def test_plain_csv_reads_like_gzip(tmp_path: Path) -> None:
    src = AV1 / "2.csv.gz"
    plain = tmp_path / "2.csv"
    plain.write_bytes(gzip.decompress(src.read_bytes()))
    a, b = read_av1_file(src), read_av1_file(plain)
    for name in ("positions", "headings", "valid"):
        assert np.array_equal(getattr(a, name), getattr(b, name))
    assert a.agent_ids == b.agent_ids and a.scene_id == b.scene_id == "2"


@needs_av1
def test_real_batch_is_valid() -> None:
    scenes = [read_av1_file(AV1 / f"{sid}.csv.gz") for sid in SAMPLE]
    b = collate(scenes, past=20, future=30)
    assert b.history.shape[2] == 20 and b.future.shape[2] == 30
    assert b.target_mask.sum(1).tolist() == [1] * len(SAMPLE)
    assert b.future_mask[b.target_mask].all() and b.history_mask[b.target_mask].all()
    for i, s in enumerate(scenes):
        assert b.excluded_agents["no_current_step"][i] == int((~s.valid[:, 19]).sum())


@needs_av1
@pytest.mark.slow
def test_read_all_av1_accounts_for_every_file() -> None:
    scenes, report = read_av1_dir(AV1)
    assert len(scenes) + report.skipped == len(list_av1_files(AV1))
    assert len({s.scene_id for s in scenes}) == len(scenes)


# --- crafted files ------------------------------------------------------------------------------
@pytest.mark.parametrize("gz", [False, True])
def test_synthetic_file(tmp_path: Path, gz: bool) -> None:
    path = write_csv(tmp_path / ("9.csv.gz" if gz else "9.csv"), synthetic_rows(), gz=gz)
    s = read_av1_file(path)
    assert s.scene_id == "9" and s.agent_ids[:2] == ["agent-id", "av-id"]
    np.testing.assert_allclose(s.positions[0, :, 0], 100 + 1.2 * np.arange(50), rtol=1e-6)
    np.testing.assert_allclose(s.headings[0], 0.0, atol=1e-6)  # moving along +x
    np.testing.assert_allclose(s.headings[1], math.pi / 2, atol=1e-6)  # AV along +y
    assert s.meta["heading_unknown_agents"] == 2  # the two standing OTHERS
    # irregular timestamps: indexed by rank, not by (t - t0) / 0.1
    assert s.valid[0].all() and s.meta["timestamps"][31] - s.meta["timestamps"][30] > 0.14


@pytest.mark.parametrize("header,match", [
    (["TIMESTAMP", "TRACK_ID", "TYPE", "X", "Y", "CITY_NAME"],
     r"column 3: expected 'OBJECT_TYPE', got 'TYPE'"),
    (["TIMESTAMP", "TRACK_ID", "OBJECT_TYPE", "X", "Y"],
     r"column 6: expected 'CITY_NAME', got None"),
    (list(HEADER) + ["Z"], r"expected 6 columns, got 7"),
    (["timestamp", "TRACK_ID", "OBJECT_TYPE", "X", "Y", "CITY_NAME"],
     r"column 1: expected 'TIMESTAMP'"),
])
def test_header_errors_name_file_and_column(tmp_path: Path, header, match) -> None:
    rows = [r + ["0"] * (len(header) - 6) for r in synthetic_rows()] if len(header) > 6 else \
        [r[: len(header)] for r in synthetic_rows()]
    path = write_csv(tmp_path / "bad.csv", rows, header)
    with pytest.raises(AV1FormatError, match=match) as e:
        read_av1_file(path)
    assert "bad.csv" in str(e.value)


@pytest.mark.parametrize("value,col,match", [
    ("nan", 3, r"column X: expected finite numbers.*NaN"),
    ("inf", 4, r"column Y: expected finite"),
    ("abc", 0, r"column TIMESTAMP: expected a number, got 'abc'"),
    ("", 3, r"column X: expected a number, got ''"),
])
def test_bad_numbers_are_errors(tmp_path: Path, value: str, col: int, match: str) -> None:
    rows = synthetic_rows()
    rows[7][col] = value
    path = write_csv(tmp_path / "5.csv", rows)
    with pytest.raises(AV1FormatError, match=match) as e:
        read_av1_file(path)
    assert "5.csv" in str(e.value) and "row 9" in str(e.value)


def _edited(edit):  # type: ignore[no-untyped-def]
    rows = synthetic_rows()
    edit(rows)
    return rows


@pytest.mark.parametrize("rows,match", [
    (_edited(lambda r: r.__setitem__(3, r[3][:5])), "row 5: expected 6 fields, got 5"),
    (_edited(lambda r: r[2].__setitem__(2, "CAR")), "OBJECT_TYPE.*'CAR'"),
    ([r for r in synthetic_rows() if r[2] != "AGENT"], "exactly one AGENT track, got 0"),
    (_edited(lambda r: r.append(list(r[0]))), "one row per track and timestamp"),
    (_edited(lambda r: r[4].__setitem__(5, "PIT")), "one city per file"),
], ids=["short row", "object type", "no agent", "duplicate row", "two cities"])
def test_other_format_errors(tmp_path: Path, rows, match) -> None:
    with pytest.raises(AV1FormatError, match=match):
        read_av1_file(write_csv(tmp_path / "a.csv", rows))


def test_skips_are_counted_with_file_names(tmp_path: Path) -> None:
    write_csv(tmp_path / "1.csv", synthetic_rows())
    write_csv(tmp_path / "2.csv", synthetic_rows(agent_missing=(3,)))
    write_csv(tmp_path / "3.csv.gz", synthetic_rows(agent_missing=(40,)), gz=True)
    write_csv(tmp_path / "10.csv", synthetic_rows(n_steps=20))
    write_csv(tmp_path / "4.csv", synthetic_rows())
    with pytest.raises(SceneSkipped) as e:
        read_av1_file(tmp_path / "2.csv")
    assert e.value.reason == "target_short_history"
    scenes, report = read_av1_dir(tmp_path)
    assert [s.scene_id for s in scenes] == ["1", "4"]
    assert report.kept == 2 and report.skipped == 3
    assert report.names == {"target_short_history": ["2.csv"],
                            "target_short_future": ["3.csv.gz"], "num_steps": ["10.csv"]}
    # past=2, future=30 needs steps 0..31 only: step 40 no longer matters, step 3 is future now
    scenes, report = read_av1_dir(tmp_path, past=2, future=30)
    assert [s.scene_id for s in scenes] == ["1", "3", "4"]
    assert all(s.current_index == 1 for s in scenes)
    assert report.names == {"target_short_future": ["2.csv"], "num_steps": ["10.csv"]}


def test_format_errors_raise_or_count(tmp_path: Path) -> None:
    write_csv(tmp_path / "1.csv", synthetic_rows())
    rows = synthetic_rows()
    rows[0][3] = "nan"
    write_csv(tmp_path / "2.csv", rows)
    with pytest.raises(AV1FormatError, match="2.csv"):
        read_av1_dir(tmp_path)
    scenes, report = read_av1_dir(tmp_path, strict=False)
    assert len(scenes) == 1 and report.names == {"format_error": ["2.csv"]}


def test_duplicate_ids_and_natural_order(tmp_path: Path) -> None:
    for sid in ["10", "9", "100", "1"]:
        write_csv(tmp_path / f"{sid}.csv", synthetic_rows())
    assert [p.name for p in list_av1_files(tmp_path)] == ["1.csv", "9.csv", "10.csv", "100.csv"]
    write_csv(tmp_path / "9.csv.gz", synthetic_rows(), gz=True)
    with pytest.raises(ValueError, match="'9' appears twice"):
        list_av1_files(tmp_path)


# --- specs and split ----------------------------------------------------------------------------
def _dummy(sid: str, scenario: str | None = None) -> Scene:
    z = np.zeros((1, 2, 2), np.float32)
    return Scene(sid, z, z[..., 0], np.ones((1, 2), bool), ["a"], ["vehicle"],
                 np.zeros(1, np.int64), 0, 0.1,
                 meta={"scenario_id": scenario} if scenario else {})


def test_split_is_natural_and_deterministic() -> None:
    ids = [str(i) for i in range(1, 2901)]
    rng = np.random.default_rng(0)
    scenes = [_dummy(ids[i]) for i in rng.permutation(len(ids))]
    train, held = split_scenes(scenes, AV1_SPLIT[0])
    assert (len(train), len(held)) == AV1_SPLIT
    assert [s.scene_id for s in train] == ids[:2400] and [s.scene_id for s in held] == ids[2400:]
    again = split_scenes(list(reversed(scenes)), 2400)
    assert [s.scene_id for s in again[1]] == [s.scene_id for s in held]
    with pytest.raises(ValueError, match="n_train"):
        split_scenes(scenes, 3000)


def test_split_keeps_windows_of_a_scenario_together() -> None:
    scenes = [_dummy(f"{sc}@{k}", sc) for sc in ("b", "a", "c") for k in (0, 10, 20)]
    train, held = split_scenes(scenes, 2)
    assert {s.meta["scenario_id"] for s in train} == {"a", "b"}
    assert [s.scene_id for s in held] == ["c@0", "c@10", "c@20"]
    assert [s.scene_id for s in train][:3] == ["a@0", "a@10", "a@20"]


def test_natural_key() -> None:
    assert sorted(["10", "9", "a2", "a10", "1"], key=natural_key) == ["1", "9", "10", "a2", "a10"]


def test_parse_spec_and_errors(tmp_path: Path) -> None:
    assert parse_spec("av1:/x/y") == ("av1", "/x/y")
    assert parse_spec("scenes:C:/data") == ("scenes", "C:/data")
    for bad in ("av1", "csv:/x", "av1:", "/x/y"):
        with pytest.raises(ValueError, match="expected one of"):
            parse_spec(bad)
    with pytest.raises(ValueError, match="navmap"):
        load_scenes(f"scenarionet:{tmp_path}", "navmap:/maps")


def test_load_scenes_av1_and_store(tmp_path: Path) -> None:
    d = tmp_path / "csv"
    d.mkdir()
    for sid in ("3", "1", "2"):
        write_csv(d / f"{sid}.csv", synthetic_rows())
    write_csv(d / "4.csv", synthetic_rows(agent_missing=(0,)))
    scenes, report = load_scenes(f"av1:{d}", progress=False)
    assert [s.scene_id for s in scenes] == ["1", "2", "3"] and report.names == {
        "target_short_history": ["4.csv"]}
    scenes, _ = load_scenes(f"av1:{d}", progress=False, limit=2)
    assert len(scenes) == 2
    save_scenes(scenes, tmp_path / "store")
    back, report = load_scenes(f"scenes:{tmp_path / 'store'}", progress=False)
    assert [s.scene_id for s in back] == ["1", "2"] and report.kept == 2


def test_optional_readers_are_called_or_named(monkeypatch, tmp_path: Path) -> None:
    fake = types.ModuleType("trnet.data.sim")

    def load_sim_dir(path, past=20):  # no limit / future parameters: not passed
        return [_dummy(f"sim{i}") for i in range(5)], {"kept": 5, "counts": {"crash": 1},
                                                        "names": {"crash": ["ep3"]}}

    fake.load_sim_dir = load_sim_dir
    monkeypatch.setitem(sys.modules, "trnet.data.sim", fake)
    scenes, report = load_scenes(f"sim:{tmp_path}", limit=3, progress=False)
    assert len(scenes) == 3 and isinstance(report, SkipReport)
    assert report.counts == {"crash": 1} and report.kept == 3
    with pytest.raises(TypeError, match="does not accept the options"):
        load_scenes(f"sim:{tmp_path}", progress=False, episodes=3)
    monkeypatch.setitem(sys.modules, "trnet.data.av2", types.ModuleType("trnet.data.av2"))
    with pytest.raises(ImportError, match="read_av2_dir"):
        load_scenes(f"av2:{tmp_path}", progress=False)
