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
