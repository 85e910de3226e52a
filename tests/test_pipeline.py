"""The CLI end to end on a small synthetic dataset: train a first stage, cache, train a head,
evaluate two ways, and the weights folder's map requirement."""

import json

import numpy as np
import pytest

from trnet.cli import main
from trnet.data.scene import Scene
from trnet.data.store import save_scenes


def synthetic_scenes(n=20, seed=0):
    rng = np.random.default_rng(seed)
    scenes = []
    for k in range(n):
        A, T = 4, 50
        start = rng.normal(0, 15, (A, 2))
        heading = rng.uniform(-np.pi, np.pi, A)
        speed = rng.uniform(0.5, 1.5, A)
        t = np.arange(T)
        pos = start[:, None] + (speed[:, None, None] * t[None, :, None]) * np.stack(
            [np.cos(heading), np.sin(heading)], -1)[:, None]
        lanes = [p[::5].astype(np.float32) for p in pos]
        scenes.append(Scene(scene_id=f"syn{k:03d}", positions=pos.astype(np.float32),
                            headings=np.repeat(heading[:, None], T, 1).astype(np.float32),
                            valid=np.ones((A, T), bool), agent_ids=[str(i) for i in range(A)],
                            agent_types=["vehicle"] * A, target_indices=np.array([0]),
                            current_index=19, dt=0.1, map_polylines=lanes,
                            map_types=np.ones(len(lanes), np.int64)))
    return scenes


def test_cli_pipeline(tmp_path, capsys):
    save_scenes(synthetic_scenes(), tmp_path / "scenes")
    data = f"scenes:{tmp_path / 'scenes'}"
    w = tmp_path / "w"
    common = ["--epochs", "1", "--batch-size", "8"]
    assert main(["train", "--first-stage", "baseline", "--data", data, "--split", "train",
                 "--out", str(w), *common]) == 0
    assert main(["cache", "--weights", str(w), "--data", data, "--out",
                 str(tmp_path / "cache")]) == 0
    assert main(["train", "--cache", str(tmp_path / "cache"), "--out", str(w), *common,
                 "--head-option", "d_model=32", "--head-option", "num_heads=4"]) == 0
    assert (w / "trnet" / "trnet.safetensors").is_file()
    assert main(["eval", "--weights", str(w), "--data", data, "--json",
                 str(tmp_path / "a.json")]) == 0
    assert main(["eval", "--cache", str(tmp_path / "cache"), "--head", str(w / "trnet"),
                 "--json", str(tmp_path / "b.json")]) == 0
    a = json.loads((tmp_path / "a.json").read_text())
    b = json.loads((tmp_path / "b.json").read_text())
    assert a["num_samples"] == b["num_samples"] == 20
    for side in ("first_stage", "refined"):
        assert set(a[side]) >= {"minADE", "minFDE", "MR", "brier_minFDE", "k=1"}
        assert a[side]["minFDE"] == pytest.approx(b[side]["minFDE"], rel=1e-5)
    out = capsys.readouterr().out
    assert "minFDE6" in out and "first stage" in out


def test_weights_trained_with_a_map_need_it(tmp_path, capsys):
    from trnet.io.weights import write_weights_info

    write_weights_info(tmp_path, {"adapter": "baseline", "map": "navmap"})
    rc = main(["eval", "--weights", str(tmp_path), "--data", "av1:/nonexistent"])
    assert rc == 2
    assert "--map navmap:MAPDIR" in capsys.readouterr().err


def test_every_cli_option_has_help_text():
    """`trnet CMD --help` explains every option of every command."""
    import argparse

    from trnet.cli import build_parser

    missing = []

    def walk(parser: argparse.ArgumentParser, name: str) -> None:
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for sub, sp in action.choices.items():
                    walk(sp, f"{name} {sub}")
            elif not action.help:
                missing.append((name, action.option_strings or action.dest))

    walk(build_parser(), "trnet")
    assert not missing, missing
