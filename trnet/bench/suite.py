"""``trnet bench``: speed and memory of tube pooling and of TRNet, as ratios against baselines
measured in the same run. Not a test: numbers go to ``docs/results.md``."""

from __future__ import annotations

import json
import time
from pathlib import Path

import torch

from trnet.bench.synthetic import av_like_proposals, random_scene
from trnet.bench.timing import peak_extra_memory, timeit
from trnet.model.masks import tube_mask


def naive_tube_loop(traj: torch.Tensor, points: torch.Tensor, radius: float) -> torch.Tensor:
    """Algorithm 1 as a per-waypoint loop: for every proposal and waypoint, the distances to all
    points (vectorised over L only), OR-ed into the mask. ``[B,N,M,F,2]``, ``[B,L,2]``."""
    B, N, M, F, _ = traj.shape
    out = torch.zeros(B, N, M, points.shape[1], dtype=torch.bool)
    for b in range(B):
        pts = points[b]
        for n in range(N):
            for m in range(M):
                row = out[b, n, m]
                for f in range(F):
                    row |= (pts - traj[b, n, m, f]).norm(dim=-1) < radius
    return out


# --------------------------------------------------------------------------------------------
# Benchmarks
# --------------------------------------------------------------------------------------------
def bench_tube(sizes=(1_000, 10_000, 100_000), B=8, N=32, M=6, F=30, radius=20.0,
               loop_rows_cap: int = 2_000_000, log=print) -> list[dict]:
    """Tube pooling against the naive loop. The loop's time is measured on all ``B*N*M``
    proposal rows while ``rows * L`` stays under ``loop_rows_cap`` (in units of 1k), and
    otherwise on the first agents only and scaled by the row count (it is linear in rows;
    the table says so)."""
    p = av_like_proposals(B, N, M, F)
    rows = []
    prev = None
    for L in sizes:
        s = random_scene(B, L)
        pts = s.points
        mask, mem = peak_extra_memory(lambda: tube_mask(p.trajectories, pts[:, None], radius))
        t_vec = timeit(lambda: tube_mask(p.trajectories, pts[:, None], radius), repeat=3)
        n_sub = N
        while n_sub > 1 and B * n_sub * M * L > loop_rows_cap * 1000:
            n_sub //= 2
        sub = p.trajectories[:, :n_sub]
        t0 = time.perf_counter()
        ref = naive_tube_loop(sub, pts, radius)
        t_loop = (time.perf_counter() - t0) * (N / n_sub)
        assert torch.equal(ref, mask[:, :n_sub]), "tube_mask disagrees with the naive loop"
        row = {"L": L, "vectorised_s": t_vec, "loop_s": t_loop, "speedup": t_loop / t_vec,
               "peak_extra_MiB": mem, "loop_rows_measured": B * n_sub * M,
               "fraction_in_tube": float(mask.float().mean()),
               "time_growth_vs_prev": (t_vec / prev) if prev else None}
        prev = t_vec
        rows.append(row)
        log(f"  tube L={L:>7}: vectorised {t_vec * 1e3:8.1f} ms | loop {t_loop:8.2f} s"
            f"{'' if n_sub == N else ' (extrapolated from %d agents)' % n_sub} | speedup "
            f"{row['speedup']:7.1f}x | peak extra {mem:7.1f} MiB | in-tube "
            f"{row['fraction_in_tube']:.3f}")
    return rows


def bench_trnet(B=32, N=40, L=3000, M=6, F=30, D=128, targets="one", log=print) -> dict:
    """TRNet forward and forward+backward throughput (scenes/s) at AV1-like sizes."""
    from trnet import TRNet, TRNetConfig

    p = av_like_proposals(B, N, M, F, D)
    if targets == "one":
        tm = torch.zeros(B, N, dtype=torch.bool)
        tm[:, 0] = True
        p = p.replace(target_mask=tm)
    s = random_scene(B, L)
    torch.manual_seed(0)
    model = TRNet(TRNetConfig(feature_dim=D, num_modes=M, horizon=F))
    future = p.trajectories[:, :, 0] + 0.5

    def fwd():
        with torch.no_grad():
            model.eval()
            return model(p, s)

    def fwd_bwd():
        model.train()
        model.zero_grad(set_to_none=True)
        model.loss(model(p, s), future)["total"].backward()

    t_f = timeit(fwd, repeat=3)
    t_fb = timeit(fwd_bwd, repeat=3)
    out = {"B": B, "N": N, "L": L, "M": M, "F": F, "targets": targets,
           "forward_s": t_f, "forward_backward_s": t_fb,
           "forward_scenes_per_s": B / t_f, "train_scenes_per_s": B / t_fb,
           "backward_over_forward": t_fb / t_f}
    log(f"  TRNet B={B} N={N} L={L} targets={targets}: forward {t_f * 1e3:7.1f} ms "
        f"({B / t_f:6.1f} scenes/s) | fwd+bwd {t_fb * 1e3:7.1f} ms ({B / t_fb:6.1f} scenes/s) | "
        f"ratio {t_fb / t_f:.2f}x")
    return out


def bench_cache(cache_dir: str, head_dir: str, batch_size: int = 32, max_batches: int = 20,
                log=print) -> dict:
    """Throughput of a TRNet head on cached proposals: inference (no grad, eval mode) and
    training steps (forward, loss, backward, AdamW step), in scenes per second, over the first
    ``max_batches`` batches of the cache (reading from the memory-mapped shards included)."""
    from trnet.io.cache import ProposalCache
    from trnet.model.trnet import TRNet

    cache = ProposalCache(cache_dir)
    head = TRNet.from_pretrained(head_dir)
    idx = list(range(min(len(cache), batch_size * max_batches)))

    def infer() -> int:
        head.eval()
        n = 0
        with torch.no_grad():
            for b in cache.batches(batch_size, idx):
                head(b.proposals, b.scene)
                n += b.proposals.batch_size
        return n

    opt = torch.optim.AdamW(head.parameters(), lr=0.0)  # lr 0: the weights stay as loaded

    def train() -> int:
        head.train()
        n = 0
        for b in cache.batches(batch_size, idx):
            opt.zero_grad(set_to_none=True)
            head.loss(head(b.proposals, b.scene), b.future, b.future_mask)["total"].backward()
            opt.step()
            n += b.proposals.batch_size
        return n

    t0 = time.perf_counter()
    n = infer()
    t_inf = time.perf_counter() - t0
    t0 = time.perf_counter()
    train()
    t_tr = time.perf_counter() - t0
    out = {"cache": str(cache_dir), "scenes": n, "batch_size": batch_size,
           "inference_scenes_per_s": n / t_inf, "train_scenes_per_s": n / t_tr}
    log(f"  cached proposals ({n} scenes, batch {batch_size}): inference "
        f"{n / t_inf:7.1f} scenes/s | training {n / t_tr:7.1f} scenes/s")
    return out


def run(quick: bool = False, json_path: str | None = None, hivt: bool = False,
        cache: str | None = None, head: str | None = None, core: bool = True,
        latency: bool = False, hivt_train: int = 0, data: str | None = None,
        map_source: str | None = None, log=print) -> dict:
    """``core``: the tube and TRNet benchmarks; ``hivt``: HiVT-64 alone vs TwoStage(HiVT-64);
    ``cache`` and ``head``: a head's throughput on cached proposals; ``latency``: the p50/p99
    table of :mod:`trnet.latency` (batch 1, one thread); ``hivt_train``: HiVT-64 training
    steps in one process against that many ``torchrun`` processes
    (:mod:`trnet.adapters.hivt.train_bench`; real AV1 scenes with ``data``)."""
    torch.manual_seed(0)
    log(f"trnet bench (torch {torch.__version__}, {torch.get_num_threads()} threads)")
    results: dict = {"threads": torch.get_num_threads(), "torch": torch.__version__}
    if core:
        log("1. Tube pooling, B=8 N=32 M=6 F=30 tau=20 m, points uniform over 200 m x 200 m")
        results["tube"] = bench_tube(
            sizes=(1_000, 10_000) if quick else (1_000, 10_000, 100_000), log=log)
        log("2. TRNet forward/backward, AV1-like sizes")
        results["trnet"] = [bench_trnet(targets="one", log=log)]
        if not quick:
            results["trnet"].append(bench_trnet(targets="all", log=log))
    if hivt:
        log("3. HiVT-64 alone vs TwoStage(HiVT-64), batch 32 Argoverse-sized scenes")
        from trnet.adapters.hivt import bench as hivt_bench  # type: ignore[attr-defined]

        results["hivt"] = hivt_bench.run(log=log)
    if hivt_train:
        log(f"3b. HiVT-64 training, batch 32: one process against {hivt_train} processes")
        from trnet.adapters.hivt import train_bench  # type: ignore[attr-defined]

        results["hivt_train"] = train_bench.run(
            steps=3 if quick else 6, rounds=1 if quick else 2, processes=hivt_train, data=data,
            map_source=map_source, log=log)
    if cache and head:
        log("4. A TRNet head on cached proposals")
        results["cache"] = bench_cache(cache, head, log=log)
    if latency:
        from trnet.bench import latency as latency_bench

        log("5. Latency at batch 1, one CPU thread (p50 / p99 wall clock)")
        results["latency"] = latency_bench.run(repeat=10 if quick else 50,
                                               urban_repeat=3 if quick else 10, log=log)
    if json_path:
        Path(json_path).write_text(json.dumps(results, indent=2))
        log(f"wrote {json_path}")
    return results
