"""`trnet bench` runs its parts at tiny sizes (the numbers themselves go to docs/results.md)."""

import torch

from trnet.bench import suite as bench
from trnet.cli import main
from trnet.training import jobs as training_jobs


def test_bench_tube_checks_the_vectorised_mask_against_the_loop():
    rows = bench.bench_tube(sizes=(50, 400), B=2, N=3, M=2, F=6, log=lambda *_: None)
    assert [r["L"] for r in rows] == [50, 400]
    assert all(r["loop_s"] > 0 and r["vectorised_s"] > 0 and 0 <= r["fraction_in_tube"] <= 1
               for r in rows)
    assert rows[1]["time_growth_vs_prev"] is not None


def test_bench_trnet_and_cache_throughput(tmp_path):
    from test_train import make_cache

    from trnet import TRNet
    from trnet.io.cache import ProposalCache

    r = bench.bench_trnet(B=2, N=3, L=40, M=2, F=5, D=8, log=lambda *_: None)
    assert r["forward_scenes_per_s"] > 0 and r["train_scenes_per_s"] > 0
    cache = ProposalCache(make_cache(tmp_path / "cache"))
    head = TRNet(training_jobs.head_config_for(cache, d_model=16, num_heads=2))
    head.save_pretrained(tmp_path / "head")
    before = {k: v.clone() for k, v in head.state_dict().items()}
    out = bench.bench_cache(str(tmp_path / "cache"), str(tmp_path / "head"), batch_size=4,
                            log=lambda *_: None)
    assert out["scenes"] == len(cache)
    assert out["inference_scenes_per_s"] > 0 and out["train_scenes_per_s"] > 0
    saved = TRNet.from_pretrained(tmp_path / "head").state_dict()
    assert all(torch.equal(saved[k], before[k]) for k in before)  # the bench never writes


def test_bench_cli_refuses_a_cache_without_a_head(tmp_path):
    import pytest

    with pytest.raises(SystemExit, match="--cache and --head"):
        main(["bench", "--no-core", "--cache", str(tmp_path)])
