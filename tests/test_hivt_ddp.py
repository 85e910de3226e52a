"""HiVT-64 training split over torchrun processes computes the one-process step
(the whole batch's loss means rebuilt by trnet.training.loop.global_mean)."""

from __future__ import annotations

import pytest
import torch

from trnet.training.loop import global_mean


def test_global_mean_in_one_process_is_the_sum_of_the_means():
    a, b = torch.tensor(2.5, requires_grad=True), torch.tensor(-1.0)
    got = global_mean([(a, torch.tensor(7.0)), (b, torch.tensor(3.0))])
    assert torch.equal(got, a + b)
    got.backward()
    assert float(a.grad) == 1.0


def _grads(model, adapter, make, scenes, weight=None):
    model.zero_grad()
    adapter(model, make(scenes))
    p = adapter.last_loss
    loss = p["reg"] + p["cls"] if weight is None else (p["reg"] * weight[0] + p["cls"] * weight[1])
    loss.backward()
    return {n: q.grad.clone() for n, q in model.named_parameters() if q.grad is not None}, p


def test_plain_averaging_of_the_halves_would_differ():
    """The control for the next test: on the benchmark's batches the two halves' own means,
    averaged (plain DDP), are not the whole batch's gradient; weighted by their counts they are."""
    from trnet.adapters.hivt import HiVT, HiVTAdapter, HiVTConfig
    from trnet.bench.hivt_train import _batches

    torch.manual_seed(0)
    groups, make = _batches(None, None, 1, 4)
    model, adapter = HiVT(HiVTConfig(embed_dim=64, dropout=0.0)).train(), HiVTAdapter()
    full, _ = _grads(model, adapter, make, groups[0])
    halves = [_grads(model, adapter, make, groups[0][r::2]) for r in (0, 1)]
    counts = [(p["reg_items"], p["cls_items"]) for _, p in halves]
    assert counts[0] != counts[1]
    scale = max(float(g.abs().max()) for g in full.values())
    plain = max(float((full[k] - (halves[0][0][k] + halves[1][0][k]) / 2).abs().max())
                for k in full) / scale
    total = [counts[0][i] + counts[1][i] for i in (0, 1)]
    weighted = [_grads(model, adapter, make, groups[0][r::2],
                       [counts[r][i] / total[i] for i in (0, 1)])[0] for r in (0, 1)]
    exact = max(float((full[k] - weighted[0][k] - weighted[1][k]).abs().max())
                for k in full) / scale
    assert plain > 1e-3 and exact < 1e-5, (plain, exact)


@pytest.mark.slow  # two torchrun processes and one more: tens of seconds
def test_two_processes_give_the_one_process_gradient():
    """Two torchrun processes of 2 scenes each against one process of the 4: the first step's
    gradients agree to float rounding (plain averaging would not: the test above)."""
    pytest.importorskip("torch.distributed")
    from trnet.bench import hivt_train

    res = hivt_train.run(steps=1, warmup=0, processes=2, rounds=1, batch_size=4, dropout=0.0,
                         log=lambda *_: None)
    assert res["max_relative_grad_diff"] < 1e-5, res["max_relative_grad_diff"]
    per_step = res["sides"]["2 processes"][0]["peak_rss_gib_per_step"]
    assert len(per_step) == 2 and all(len(r) == 1 for r in per_step)  # both ranks reported


@pytest.mark.slow  # two short HiVT-64 runs on real AV1 files
def test_train_long_runs_in_one_and_in_two_processes(shared_data, tmp_path):
    """examples/hivt/train_long.py on 60 AV1 files, one epoch, alone and under torchrun: both
    take the same number of steps of the same batches and write their epoch log."""
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    script = str(repo / "examples" / "hivt" / "train_long.py")
    args = ["--epochs", "2", "--stop-after", "1", "--batch-size", "4", "--limit", "60",
            "--data", str(shared_data)]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    logs = {}
    for name, launch in (("one", [sys.executable, script]),
                         ("two", [sys.executable, "-m", "torch.distributed.run",
                                  "--nproc_per_node=2", "--master_port=29657", script])):
        work = tmp_path / name
        proc = subprocess.run(launch + ["--work", str(work)] + args, env=env,
                              capture_output=True, text=True, timeout=900, check=False)
        assert proc.returncode == 0, proc.stderr[-3000:]
        logs[name] = json.loads((work / "hivt_train" / "log" / "epoch-000.json").read_text())
        assert (work / "epochs" / "epoch-000.safetensors").is_file()
    assert logs["one"]["batches"] == logs["two"]["batches"] > 0
    assert logs["one"]["step"] == logs["two"]["step"]
    for name in logs:
        assert 0.0 < logs[name]["val_minFDE6"] < 100.0
