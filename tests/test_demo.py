"""`trnet demo` runs from a fresh install on the bundled scenes and weights: real Argoverse 1
held-out sequences by default, the simulated set with --sim."""

import json
from pathlib import Path

import pytest

import trnet
from trnet.cli import demo, main
from trnet.data.compact import load_compact

ASSETS = Path(trnet.__file__).parent / "assets"


def _check_picture(out: Path, r: dict) -> None:
    png = (out / "demo.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 50_000
    labels = [p["label"] for p in r["panels"]]
    assert labels[:2] == ["first held-out target #1", "first held-out target #2"]
    assert labels[2] == "largest improvement"
    assert labels[3] in ("largest degradation", "smallest improvement (no target got worse)")
    gain, loss = r["panels"][2]["minFDE_change_m"], r["panels"][3]["minFDE_change_m"]
    assert gain <= loss


def test_demo_runs_on_the_bundled_real_scenes(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "first stage" in out and "minFDE6" in out and "paired bootstrap" in out
    r = json.loads((tmp_path / "results.json").read_text())
    scenes, _ = load_compact(ASSETS / "av1" / "heldout.safetensors")
    assert r["data"] == "av1" and r["num_samples"] == len(scenes) == 300
    _check_picture(tmp_path, r)


def test_the_bundled_real_scenes_are_the_first_held_out_ones(shared_data):
    """The bundle is the first 300 of the 500 held-out sequences (never fitted or used for a
    choice), equal to the source files within float32 rounding of the offsets, and HiVT-64
    proposes exactly the same on both."""
    import numpy as np

    from trnet.data.sources import AV1_SPLIT, load_scenes, split_scenes

    scenes, _ = load_scenes(f"av1:{shared_data / 'av1'}",
                            f"navmap:{shared_data / 'av1-navmap'}", progress=False)
    _, held = split_scenes(scenes, AV1_SPLIT[0])
    bundled, _ = load_compact(ASSETS / "av1" / "heldout.safetensors")
    assert [s.scene_id for s in bundled] == [s.scene_id for s in held[:300]]
    for a, b in zip(held[:300], bundled):
        assert np.array_equal(a.valid, b.valid)
        assert np.abs(a.positions[a.valid] - b.positions[b.valid]).max() <= 1e-4
        assert sum(map(len, a.map_polylines)) == sum(map(len, b.map_polylines))
    import torch
    from trnet.adapters.hivt import load_first_stage

    first = load_first_stage(ASSETS / "hivt" / "first_stage")
    with torch.no_grad():
        pa, _ = first.adapter(first.predictor, first.make_batch(held[:16]))
        pb, _ = first.adapter(first.predictor, first.make_batch(bundled[:16]))
    assert torch.equal(pa.trajectories, pb.trajectories) and torch.equal(pa.scores, pb.scores)


def test_the_bundled_real_scenes_carry_their_licence():
    text = (ASSETS / "av1" / "LICENSE.md").read_text()
    assert "CC BY-NC-SA 4.0" in text and "CC BY-NC 4.0" in text and "OpenStreetMap" in text
    import safetensors

    with safetensors.safe_open(str(ASSETS / "av1" / "heldout.safetensors"), "np") as f:
        assert "CC BY-NC-SA 4.0" in f.metadata()["attribution"]
    weights = (ASSETS / "hivt" / "LICENSE.md").read_text()
    assert "CC BY-NC-SA 4.0" in weights and "OpenStreetMap" in weights


def test_demo_sim_runs_on_the_bundled_simulated_scenes(tmp_path, capsys):
    assert main(["demo", "--sim", "--out", str(tmp_path)]) == 0
    r = json.loads((tmp_path / "results.json").read_text())
    train, held, _ = demo.demo_split()
    assert len(train) + len(held) == 300 and not {s.scene_id for s in train} & {
        s.scene_id for s in held}
    assert r["data"] == "simulated"
    assert r["num_samples"] == sum(len(s.target_indices) for s in held)
    _check_picture(tmp_path, r)


def test_demo_train_needs_sim(tmp_path):
    with pytest.raises(ValueError, match="--sim --train"):
        demo.run(tmp_path, train=True)


def test_train_demo_trains_on_out_of_fold_proposals_and_the_demo_loads_its_weights(tmp_path):
    from trnet.io.cache import ProposalCache

    train, held, _ = demo.demo_split()
    train, held = train[:12], held[:3]
    weights = demo.train_demo(train, held, tmp_path, epochs=1, progress=False)
    info = json.loads((weights / "weights.json").read_text())
    assert info["head_training"] == "out-of-fold proposals, 2 folds"
    # every training scene is proposed on exactly once, by the fold that did not train on it
    cache = ProposalCache(tmp_path / "oof" / "cache")
    assert sorted(cache.index["scene_ids"]) == sorted(s.scene_id for s in train)
    assert (tmp_path / "oof" / "fold0" / "first_stage").is_dir()
    assert (tmp_path / "oof" / "fold1" / "first_stage").is_dir()
    r = demo.run(tmp_path / "out", sim=True, weights_dir=weights, progress=False)
    assert r["weights"] == str(weights) and r["num_samples"] > 0
