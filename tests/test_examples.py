"""The examples run end to end on a few real sequences (skipped without ../shared/data). Each
trains in a subprocess for tens of seconds, so they are slow tests (CI's second step)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def run(args, timeout=600):
    proc = subprocess.run([sys.executable, *args], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stdout


@pytest.mark.slow
def test_hivt_example_end_to_end(shared_data, tmp_path):
    out = run(["examples/hivt/run.py", "--work", str(tmp_path), "--epochs", "1",
               "--head-epochs", "1", "--limit", "20", "--batch-size", "8"])
    assert "minFDE6" in out
    r = json.loads((tmp_path / "results.json").read_text())
    assert r["both"]["num_samples"] == r["counts"]["heldout"] == 4
    for side in ("first_stage", "refined"):
        assert set(r["both"][side]) >= {"minADE", "minFDE", "MR", "brier_minFDE"}
    # the CLI reproduces the evaluation from the weights folder it wrote
    (tmp_path / "trnet").symlink_to(tmp_path / "head_both" / "trnet")
    res = tmp_path / "cli.json"
    from trnet.cli import main

    assert main(["eval", "--adapter", "hivt", "--weights", str(tmp_path), "--data",
                 f"av1:{shared_data / 'av1'}", "--map", f"navmap:{shared_data / 'av1-navmap'}",
                 "--limit", "20", "--split", "heldout", "--json", str(res)]) == 0
    cli = json.loads(res.read_text())
    assert cli["num_samples"] == 4
    assert cli["refined"]["minFDE"] == pytest.approx(r["both"]["refined"]["minFDE"], rel=1e-4)
    # the run writes paired bootstraps between its heads and the first stage
    paired = r["paired"]["both vs first"]["minFDE"]
    want = (r["both"]["refined"]["minFDE"] / r["both"]["first_stage"]["minFDE"]) - 1
    assert paired["change"] == pytest.approx(want, rel=1e-9) and paired["num_samples"] == 4
    # --first-stage reuses those weights untrained; --hivt-lanes none makes HiVT blind to the map
    blind = tmp_path / "blind"
    run(["examples/hivt/run.py", "--work", str(blind), "--first-stage",
         str(tmp_path / "first_stage"), "--hivt-lanes", "none", "--head-epochs", "1",
         "--limit", "20", "--variants", "pia"])
    assert json.loads((blind / "first_stage" / "hivt_adapter.json").read_text()) == {
        "lane_types": []}
    rb = json.loads((blind / "results.json").read_text())
    assert rb["counts"]["hivt_epochs"] is None and "pia vs first" in rb["paired"]
    assert rb["pia"]["first_stage"]["minFDE"] != r["both"]["first_stage"]["minFDE"]  # no lanes


@pytest.mark.slow  # about 1-2 minutes: HiVT-64 on 500 sequences; .ci/run runs the slow tests too
def test_committed_hivt_weights_reproduce_the_documented_evaluation(shared_data, tmp_path,
                                                                     capsys):
    """`trnet eval` on the 500 held-out sequences gives the numbers examples/hivt/run.py
    recorded (examples/hivt/heldout_reference.json, the table in docs/results.md)."""
    weights = REPO / "examples" / "hivt" / "weights"
    if not (weights / "weights.json").is_file():
        pytest.skip("examples/hivt/weights is not written yet")
    from trnet.cli import main

    res = tmp_path / "out.json"
    assert main(["eval", "--adapter", "hivt", "--weights", str(weights), "--data",
                 f"av1:{shared_data / 'av1'}", "--map", f"navmap:{shared_data / 'av1-navmap'}",
                 "--split", "heldout", "--json", str(res)]) == 0
    got = json.loads(res.read_text())
    want = json.loads((REPO / "examples" / "hivt" / "heldout_reference.json").read_text())
    assert got["num_samples"] == want["num_samples"] == 500
    for side in ("first_stage", "refined"):
        for m in ("minADE", "minFDE", "MR", "brier_minFDE"):
            assert got[side][m] == pytest.approx(want[side][m], rel=1e-5, abs=1e-9), (side, m)
    # without the map it was trained with, it refuses and names --map
    capsys.readouterr()
    assert main(["eval", "--adapter", "hivt", "--weights", str(weights), "--data",
                 f"av1:{shared_data / 'av1'}", "--limit", "3", "--json",
                 str(tmp_path / "x.json")]) == 2
    assert "--map navmap:MAPDIR" in capsys.readouterr().err


@pytest.mark.slow
def test_av1_ablation_example_end_to_end(shared_data, tmp_path):
    run(["examples/av1/run_ablation.py", "--work", str(tmp_path), "--limit", "20",
         "--first-epochs", "1", "--head-epochs", "1"])
    r = json.loads((tmp_path / "results.json").read_text())
    assert set(r) == {"baseline_navmap", "baseline_none"}
    nav = r["baseline_navmap"]
    assert nav["counts"] == {**nav["counts"], "train": 16, "heldout": 4}
    for name in ("pia", "tqsa", "both"):
        assert nav[name]["num_samples"] == 4
        assert nav[name]["first_stage"] == nav["first_stage"]["first_stage"]
    assert set(nav["paired"]) == {"pia vs first", "tqsa vs first", "both vs first",
                                  "tqsa vs pia", "both vs tqsa"}
    change = nav["paired"]["both vs first"]["minFDE"]["change"]
    want = nav["both"]["refined"]["minFDE"] / nav["first_stage"]["first_stage"]["minFDE"] - 1
    assert change == pytest.approx(want, rel=1e-9)
    assert "pia" not in r["baseline_none"]  # heads only on the map-aware first stage


@pytest.mark.slow
def test_custom_predictor_route_api_and_cli(shared_data, tmp_path):
    """examples/custom: a GRU predictor of "our own" is trained, wrapped, cached, given a head,
    saved, reloaded and evaluated, through the API and the CLI (--adapter MODULE:CALLABLE)."""
    run(["examples/custom/run.py", "--out", str(tmp_path), "--limit", "60", "--gru-epochs", "1",
         "--head-epochs", "1", "--cli"])
    r = json.loads((tmp_path / "result.json").read_text())
    assert r["num_samples"] == 12 and "minFDE" in r["paired"]
    for side in ("first_stage", "refined"):  # the reloaded TwoStage live == its cached proposals
        assert abs(r[side]["minFDE"] - r["from_cache"][side]["minFDE"]) < 1e-4
    cli = r["cli"]  # the CLI cached the same predictor on the same held-out split
    assert cli["num_samples"] == 12
    assert abs(cli["first_stage"]["minFDE"] - r["first_stage"]["minFDE"]) < 1e-4
    assert (tmp_path / "twostage" / "trnet.safetensors").is_file()
