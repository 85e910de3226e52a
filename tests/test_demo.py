"""`trnet demo` runs from a fresh install on the bundled scenes and weights: real Argoverse 1
held-out sequences by default, the simulated set with --sim."""

import json
import sys
from pathlib import Path

import pytest

import trnet
from trnet.cli import demo, main
from trnet.data.compact import load_compact

ASSETS = Path(trnet.__file__).parent / "assets"


def _check_picture(out: Path, r: dict) -> None:
    """The picture's panels follow the stated rule: the largest improvement and the median of
    the visible improvements, then the same for degradations (or a note that a group is
    empty)."""
    png = (out / "demo.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 50_000
    assert r["picture"] == str(out / "demo.png")
    panels = r["panels"]
    labels = [p["label"] for p in panels]
    gains = [p for p in panels if "improvement" in p["label"]]
    losses = [p for p in panels if "degradation" in p["label"]]
    assert labels.index(gains[0]["label"]) < labels.index(losses[0]["label"])  # gains on top
    for group, sign in ((gains, -1), (losses, 1)):
        if group[0]["scene"] is None:
            assert group[0]["label"].startswith("no target with a")
            continue
        assert group[0]["label"] in ("largest improvement", "largest degradation")
        changes = [p["minFDE_change_m"] for p in group]
        assert all(c * sign > demo.VISIBLE for c in changes)
        assert abs(changes[0]) >= max(abs(c) for c in changes)  # the extreme comes first
        if len(group) > 1:
            assert group[1]["label"].startswith("median ")


def test_demo_runs_on_the_bundled_real_scenes(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "first stage" in out and "minFDE6" in out and "paired bootstrap" in out
    r = json.loads((tmp_path / "results.json").read_text())
    scenes, _ = load_compact(ASSETS / "av1" / "heldout.safetensors")
    assert r["data"] == "av1" and r["num_samples"] == len(scenes) == 300
    # the demo's numbers: minFDE6 2.035 -> 1.928 m, -5.3%
    assert round(r["first_stage"]["minFDE"], 3) == 2.035
    assert round(r["refined"]["minFDE"], 3) == 1.928
    assert round(r["paired"]["minFDE"]["change"] * 100, 1) == -5.3
    _check_picture(tmp_path, r)
    assert [p["label"] for p in r["panels"]][::2] == ["largest improvement",
                                                       "largest degradation"]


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


def test_demo_headline_carries_the_gain_and_its_interval():
    result = {"k": 6, "num_samples": 300, "first_stage": {"minFDE": 2.0353},
              "refined": {"minFDE": 1.9276},
              "paired": {"minFDE": {"change": -0.053, "ci": [-0.0838, -0.0206],
                                    "p_no_gain": 0.0006}}}
    text = demo.headline(result)
    assert text == ("minFDE6 2.035 m → 1.928 m (-5.3%, paired bootstrap 95% CI [-8.4%, -2.1%], "
                    "P(no gain) 0.001) over 300 held-out targets")


def test_demo_without_matplotlib_says_so_before_the_evaluation(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # as if trnet[viz] were not installed
    assert "pip install 'trnet[viz]'" in demo.picture_unavailable()

    class Stop(Exception):
        pass

    def evaluation(*args, **kwargs):
        printed = capsys.readouterr().out
        assert "trnet demo: no demo.png: the picture needs matplotlib: pip install " \
               "'trnet[viz]'; the table and results.json only" in printed
        assert kwargs["on_batch"] is None  # nothing is collected for a picture
        raise Stop

    monkeypatch.setattr(demo.ev, "evaluate_two_stage", evaluation)
    with pytest.raises(Stop):
        demo.run(tmp_path / "out", sim=True, progress=False)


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
