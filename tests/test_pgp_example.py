"""PGP's training losses (hand-made cases), the adapter's first-stage loss, the flip
augmentation, and ``examples/pgp/run.py`` end to end on a few real windows, reproduced by
``trnet eval``."""

import importlib.util
import json
import math
from pathlib import Path

import pytest
import torch
from helpers import SHARED_DATA, needs_shared

from trnet.adapters.pgp import PGP, AggregatorConfig, DecoderConfig, PGPAdapter, PGPConfig
from trnet.adapters.pgp.batch import build_pgp_batch
from trnet.adapters.pgp.loss import PGPLoss, min_ade_k, pgp_loss, pi_bc

REPO = Path(__file__).resolve().parents[1]
SN = SHARED_DATA / "scenarionet"
needs_data = needs_shared("scenarionet/nuscenes_0")


def load_example():
    spec = importlib.util.spec_from_file_location("pgp_example", REPO / "examples/pgp/run.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


# --- min_ade_k ------------------------------------------------------------------------------
def test_min_ade_is_zero_for_a_perfect_mode_and_hand_computed_otherwise():
    gt = torch.tensor([[[0.0, 1.0], [0.0, 2.0], [0.0, 3.0]]])         # [1,3,2]
    traj = torch.stack([gt[0] + torch.tensor([3.0, 4.0]),            # 5 m off everywhere
                        gt[0],                                        # perfect
                        gt[0] * 0]).unsqueeze(0)                      # [1,3,3,2]
    probs = torch.tensor([[0.5, 0.3, 0.2]])
    assert min_ade_k(traj, probs, gt, k=3).item() == 0.0
    # k=1 keeps only the best-ranked mode: 5 m off at every step
    assert min_ade_k(traj, probs, gt, k=1).item() == pytest.approx(5.0)
    # the third mode alone: |(0,1)|, |(0,2)|, |(0,3)| -> ADE 2
    assert min_ade_k(traj, torch.tensor([[0.1, 0.2, 0.7]]), gt, k=1).item() == pytest.approx(2.0)
    # a mask averages over the observed steps only: steps 0 and 1 of the third mode -> 1.5
    valid = torch.tensor([[True, True, False]])
    got = min_ade_k(traj, torch.tensor([[0.1, 0.2, 0.7]]), gt, k=1, valid=valid)
    assert got.item() == pytest.approx(1.5)


def test_min_ade_matches_brute_force():
    g = torch.Generator().manual_seed(0)
    traj, gt = torch.randn(4, 6, 5, 2, generator=g), torch.randn(4, 5, 2, generator=g)
    probs = torch.rand(4, 6, generator=g)
    got = min_ade_k(traj, probs, gt, k=3)
    for b in range(4):
        top = sorted(range(6), key=lambda m: -probs[b, m].item())[:3]
        ades = [sum(math.dist(traj[b, m, t].tolist(), gt[b, t].tolist()) for t in range(5)) / 5
                for m in top]
        assert got[b].item() == pytest.approx(min(ades), rel=1e-5)


def test_min_ade_rejects_bad_shapes():
    with pytest.raises(ValueError, match="probs"):
        min_ade_k(torch.zeros(2, 3, 4, 2), torch.zeros(2, 4), torch.zeros(2, 4, 2))
    with pytest.raises(ValueError, match="valid step"):
        min_ade_k(torch.zeros(1, 3, 4, 2), torch.zeros(1, 3), torch.zeros(1, 4, 2),
                  valid=torch.zeros(1, 4, dtype=torch.bool))


# --- pi_bc ----------------------------------------------------------------------------------
def hand_policy():
    """Three nodes, two edge slots plus the terminal edge. Node 0: to node 1 (p=1/4), to node
    2 (1/4), stop (1/2); node 1: to node 2 (1/5), no second edge, stop (4/5); node 2: stop (1)."""
    p = torch.tensor([[[0.25, 0.25, 0.5], [0.2, 0.0, 0.8], [0.0, 0.0, 1.0]]])
    return p.log()                                   # log 0 = -inf where there is no edge


def test_pi_bc_is_the_hand_computed_nll_of_the_ground_truth_traversal():
    pi = hand_policy()
    evf = torch.zeros_like(pi)
    evf[0, 0, 0] = 1        # node 0 -> node 1
    evf[0, 1, 2] = 1        # node 1 -> its goal
    # -(log 1/4 + log 4/5) = log 5
    assert pi_bc(pi, evf).item() == pytest.approx(math.log(5.0), rel=1e-6)
    only_stop = torch.zeros_like(pi)
    only_stop[0, 2, 2] = 1
    assert pi_bc(pi, only_stop).item() == pytest.approx(0.0, abs=1e-7)


def test_pi_bc_refuses_a_visited_edge_that_does_not_exist():
    pi = hand_policy()
    evf = torch.zeros_like(pi)
    evf[0, 1, 1] = 1
    with pytest.raises(ValueError, match="edge 1 of node 1"):
        pi_bc(pi, evf)


def test_pgp_loss_weights_rows_and_counts():
    pi = hand_policy().expand(3, -1, -1).clone()
    evf = torch.zeros_like(pi)
    evf[:, 0, 0] = 1
    evf[:, 1, 2] = 1
    gt = torch.zeros(3, 2, 2)
    traj = torch.zeros(3, 2, 2, 2)
    traj[:, 0] += torch.tensor([3.0, 4.0])           # mode 0: 5 m off; mode 1: perfect
    traj[2, 1] += torch.tensor([0.0, 1.0])           # row 2: best is 1 m off
    out = {"traj": traj, "probs": torch.tensor([[0.6, 0.4]] * 3), "pi": pi}
    valid = torch.tensor([[True, True], [True, False], [True, True]])
    got = pgp_loss(out, {"traj": gt, "evf_gt": evf, "traj_valid": valid})
    # row 1 has an incomplete future: rows 0 and 2 remain, ADEs 0 and 1
    assert int(got["rows_used"]) == 2 and int(got["rows_incomplete"]) == 1
    assert got["min_ade_k"].item() == pytest.approx(0.5)
    assert got["pi_bc"].item() == pytest.approx(math.log(5.0), rel=1e-6)
    assert got["total"].item() == pytest.approx(0.5 + 0.5 * math.log(5.0), rel=1e-6)
    # k=1: only mode 0 (prob 0.6), 5 m off everywhere
    k1 = PGPLoss(k=1)(out, {"traj": gt, "evf_gt": evf}, rows=torch.tensor([True, False, False]))
    assert k1["min_ade_k"].item() == pytest.approx(5.0)
    assert int(k1["rows_used"]) == 1 and int(k1["rows_incomplete"]) == 0
    none = pgp_loss(out, {"traj": gt, "evf_gt": evf}, rows=torch.zeros(3, dtype=torch.bool))
    assert none["total"].item() == 0.0 and int(none["rows_used"]) == 0


def test_the_loss_reaches_the_decoder_through_the_cluster_means():
    from trnet.adapters.pgp import synthetic_inputs

    torch.manual_seed(0)
    model = PGP(PGPConfig(aggregator=AggregatorConfig(num_samples=40, horizon=5),
                          decoder=DecoderConfig(num_samples=40))).train()
    inputs = synthetic_inputs(batch=2, seed=3)
    out = model(inputs, generator=torch.Generator().manual_seed(1), random_state=1)
    s_next = inputs["map_representation"]["s_next"]
    evf = torch.zeros_like(out["pi"])
    evf[:, 0, -1] = 1                                 # every row stops at node 0's goal
    assert s_next.shape == evf.shape
    loss = pgp_loss(out, {"traj": torch.zeros(2, 12, 2), "evf_gt": evf})
    loss["total"].backward()
    assert model.decoder.op_traj.weight.grad.abs().sum() > 0        # through min_ade_k
    assert model.aggregator.pi_op_goal.weight.grad.abs().sum() > 0  # through pi_bc


# --- flips ----------------------------------------------------------------------------------
def test_flip_horizontal_mirrors_only_the_chosen_rows_and_is_an_involution():
    from trnet.adapters.pgp import synthetic_inputs

    ex = load_example()
    inputs = synthetic_inputs(batch=3, seed=2)
    gt = {"traj": torch.randn(3, 12, 2), "evf_gt": torch.zeros(3, 12, 4)}
    before = {k: v.clone() for k, v in [("t", inputs["target_agent_representation"]),
                                        ("g", gt["traj"])]}
    flip = torch.tensor([True, False, True])
    a, b = ex.flip_horizontal(inputs, gt, flip)
    t0, t1 = inputs["target_agent_representation"], a["target_agent_representation"]
    assert torch.equal(t1[1], t0[1])
    assert torch.equal(t1[0][:, [0, 4]], -t0[0][:, [0, 4]])
    assert torch.equal(t1[0][:, 1:4], t0[0][:, 1:4])
    lf0 = inputs["map_representation"]["lane_node_feats"]
    lf1 = a["map_representation"]["lane_node_feats"]
    assert torch.equal(lf1[2][..., [0, 2]], -lf0[2][..., [0, 2]])
    assert torch.equal(b["traj"][0, :, 0], -gt["traj"][0, :, 0])
    assert torch.equal(b["traj"][1], gt["traj"][1])
    assert a["map_representation"]["s_next"] is inputs["map_representation"]["s_next"]
    c, d = ex.flip_horizontal(a, b, flip)
    assert torch.equal(c["surrounding_agent_representation"]["vehicles"],
                       inputs["surrounding_agent_representation"]["vehicles"])
    assert torch.equal(d["traj"], gt["traj"])
    # the caller's tensors are untouched
    assert torch.equal(inputs["target_agent_representation"], before["t"])
    assert torch.equal(gt["traj"], before["g"])


# --- on real scenes ---------------------------------------------------------------------------
@needs_data
def test_adapter_reports_pgp_loss_in_training_mode_only():
    import numpy as np

    from trnet.data.batch import collate
    from trnet.data.scenarionet import read_scenarionet_dir

    scenes, _ = read_scenarionet_dir(SN / "nuscenes_1", past=7, future=12, rate_hz=2, limit=1)
    batch = collate(scenes[:1], 7, 12, max_agents=12)
    torch.manual_seed(0)
    model = PGP(PGPConfig(aggregator=AggregatorConfig(num_samples=60),
                          decoder=DecoderConfig(num_samples=60)))
    pb = build_pgp_batch(batch)
    adapter = PGPAdapter(seed=4, chunk_size=64)
    model.eval()
    assert adapter(model, pb)[0].first_stage_loss is None
    model.train()
    p, _ = adapter(model, pb)
    assert p.first_stage_loss is not None and p.first_stage_loss.requires_grad
    # the same draws outside the adapter: the loss on the target rows
    out = model(pb.inputs, generator=torch.Generator().manual_seed(4),
                random_state=np.random.RandomState(4))
    rows = pb.target_mask[pb.rows[:, 0], pb.rows[:, 1]]
    want = pgp_loss(out, pb.ground_truth, rows)
    assert int(want["rows_used"]) == int(batch.target_mask.sum()) > 0
    assert adapter.last_stats["first_stage_loss_rows"] == int(want["rows_used"])
    assert p.first_stage_loss.item() == pytest.approx(want["total"].item(), rel=1e-5)
    assert math.isfinite(want["pi_bc"].item())
    # a chunked run averages over the same rows
    p2, _ = PGPAdapter(seed=4, chunk_size=5)(model, pb)
    assert math.isfinite(p2.first_stage_loss.item())


@needs_data
def test_example_end_to_end_and_reproduced_by_the_cli(tmp_path):
    from trnet.cli import main as cli

    ex = load_example()
    work, weights = tmp_path / "work", tmp_path / "weights"
    out = ex.main(["--data", str(SN), "--work", str(work), "--weights-out", str(weights),
                   "--limit-files", "3", "--max-windows", "2", "--pgp-epochs", "1",
                   "--train-samples", "20", "--eval-samples", "40", "--head-epochs", "1",
                   "--max-agents", "8", "--quiet"])
    c = out["counts"]
    # 3 files -> 3 scenes: 2 train, 1 held out, disjoint
    assert c["train_scenes"] == ["scene-0061", "scene-0103"]
    assert c["heldout_scenes"] == ["scene-0553"]
    assert c["pgp_train_windows"] == c["head_train_windows"] == c["heldout_windows"] == 2
    assert c["pgp_train_samples"] > 0 and out["heldout"]["num_samples"] > 0
    for part in ("heldout", "train", "heldout_cli_windows"):
        r = out[part]
        assert r["convention"] == "nuscenes" and r["k"] == 10 and "k=5" in r["first_stage"]
        for side in ("first_stage", "refined"):
            assert all(math.isfinite(r[side][m]) for m in ("minADE", "minFDE", "MR"))
            # top-10 of 10 modes is at least as good as top-5
            assert r[side]["minFDE"] <= r[side]["k=5"]["minFDE"] + 1e-6
    assert len(out["pgp_history"]) == 1
    # the weights folder layout
    info = json.loads((weights / "weights.json").read_text())
    assert (info["adapter"], info["past"], info["future"], info["map"]) == ("pgp", 31, 64, None)
    assert info["epochs"] == {"pgp": 1, "trnet": 1}
    for f in ("first_stage/pgp.safetensors", "first_stage/pgp_config.json",
              "first_stage/pgp_adapter.json", "trnet/trnet.safetensors",
              "trnet/trnet_config.json"):
        assert (weights / f).is_file(), f
    # trnet eval on the held-out scene's file gives exactly the run's number
    res = tmp_path / "cli.json"
    rc = cli(["eval", "--adapter", "pgp", "--weights", str(weights), "--data",
              f"scenarionet:{SN / 'nuscenes_1'}", "--limit", "1", "--json", str(res),
              "--convention", "nuscenes", "--k", "10", "--k", "5"])
    assert rc == 0
    assert json.loads(res.read_text()) == out["heldout_cli_windows"]


@pytest.mark.slow  # PGP over every window of the held-out scenes
@needs_data
def test_committed_weights_evaluate_through_the_cli(tmp_path):
    from trnet.cli import main as cli

    weights = REPO / "examples" / "pgp" / "weights"
    if not (weights / "weights.json").is_file():
        pytest.skip("examples/pgp/weights is not written yet")
    res = tmp_path / "w.json"
    rc = cli(["eval", "--adapter", "pgp", "--weights", str(weights), "--data",
              f"scenarionet:{SN / 'nuscenes_4'}", "--json", str(res),
              "--convention", "nuscenes", "--k", "10", "--k", "5"])
    assert rc == 0
    r = json.loads(res.read_text())
    # the two held-out scenes reproduce the numbers recorded by examples/pgp/run.py
    expected = json.loads((REPO / "examples" / "pgp" / "heldout_reference.json").read_text())
    assert r["num_samples"] == expected["num_samples"] > 0
    def flat(d, pre=""):
        out = {}
        for k, v in d.items():
            out.update(flat(v, f"{pre}{k}/") if isinstance(v, dict) else {pre + k: v})
        return out

    got, want = flat(r), flat(expected)
    # the reference predates the "paired" bootstrap; everything else is the same set of keys
    assert {k for k in got if not k.startswith("paired/")} == want.keys()
    change = r["refined"]["minFDE"] / r["first_stage"]["minFDE"] - 1
    assert r["paired"]["minFDE"]["change"] == pytest.approx(change, rel=1e-9)
    for key, v in want.items():  # float summation order may differ between processes
        assert got[key] == (pytest.approx(v, rel=1e-6, abs=1e-9)
                            if isinstance(v, float) else v), key
