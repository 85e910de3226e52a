"""`trnet demo` runs from a fresh install on the bundled scenes and weights."""

import json

from trnet import demo
from trnet.cli import main


def test_demo_runs_on_bundled_assets(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "first stage" in out and "minFDE6" in out
    r = json.loads((tmp_path / "results.json").read_text())
    train, held, _ = demo.demo_split()
    assert len(train) + len(held) == 300 and not {s.scene_id for s in train} & {
        s.scene_id for s in held}
    assert r["num_samples"] == sum(len(s.target_indices) for s in held)
    assert r["refined"]["minFDE"] != r["first_stage"]["minFDE"]
    png = (tmp_path / "demo.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 50_000


def test_train_demo_trains_on_out_of_fold_proposals_and_the_demo_loads_its_weights(tmp_path):
    from trnet.cache import ProposalCache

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
    r = demo.run(tmp_path / "out", scenes_dir=None, weights_dir=weights, progress=False,
                 max_examples=1)
    assert r["weights"] == str(weights) and r["num_samples"] > 0
