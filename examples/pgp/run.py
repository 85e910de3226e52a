"""R-Pred's nuScenes setting on the real ScenarioNet nuScenes scenes.

    python examples/pgp/run.py                       # ~15 min on one CPU core
    python examples/pgp/run.py --work runs/pgp --weights-out examples/pgp/weights

1. Read the ten nuScenes v1.0-mini scenes of ``../shared/data/scenarionet`` (``nuscenes_0..4``;
   other datasets in the folder, the Waymo ``overpass`` scene, are counted and left out) as 2 Hz
   windows: 3 s of past (PGP's 2 s history plus the two keyframes its motion states look back
   to; ``past=7``) and 6 s of future (``future=12``).
2. Split by scene: the first 80% of the scenes in id order train (8), the rest are held out (2).
3. Train the PGP port (:class:`trnet.adapters.pgp.PGP`) on the target vehicles of the training
   windows with PGP's own loss (:mod:`trnet.adapters.pgp.loss`).
4. Cache its frozen proposals (``trnet.training.build_cache`` through the PGP ``FirstStage``, loaded
   back from the saved weights exactly as ``trnet eval --adapter pgp`` loads them).
5. Train a TRNet head on the cached training windows.
6. Evaluate first stage vs refined on the held-out windows with the nuScenes convention at k=10
   and k=5, also on the held-out windows exactly as ``trnet eval`` reads them (10 Hz,
   non-overlapping), and write the weights folder and a JSON result.

The data set is tiny: the numbers show that the pipeline works on real nuScenes data, not a
benchmark. Reductions against the official PGP recipe (all options below): far fewer training
samples and epochs, ``--train-samples`` traversal/latent samples per agent while training
(official 1,000; evaluation and caching use 1,000), a cosine learning-rate schedule in place of
StepLR(10, 0.5).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import shutil
import sys
import time
from collections import Counter
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import torch

from trnet.adapter import load_first_stage as load_named
from trnet.adapters.pgp import (
    PGP,
    AggregatorConfig,
    DecoderConfig,
    PGPConfig,
    PGPInputConfig,
    build_sample,
    collate_pgp,
    load_first_stage,
    prepare_scene,
    save_first_stage,
)
from trnet.adapters.pgp.loss import PGPLoss
from trnet.data.scene import Scene
from trnet.data.sources import load_scenes, split_key, split_scenes
from trnet.evaluation import evaluators as ev
from trnet.io import weights
from trnet.io.cache import ProposalCache
from trnet.io.checkpoint import atomic_write_text
from trnet.model.trnet import TRNet
from trnet.training import jobs as training_jobs
from trnet.training.loop import TrainConfig, epoch_indices, fit

REPO = Path(__file__).resolve().parents[2]
DATA = REPO.parent / "shared" / "data" / "scenarionet"
WEIGHTS = Path(__file__).resolve().parent / "weights"
DATASET = "nuscenes"
PAST, FUTURE, RATE_HZ = 7, 12, 2.0      # the 2 Hz windows of this script
CLI_PAST, CLI_FUTURE = 31, 64           # the same windows at the files' 10 Hz (trnet eval reads)
HISTORY_S = 3.0                         # what the first stage's batcher keeps of the past
KS = (10, 5)                            # the nuScenes convention's headline k first


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(DATA), help="folder of ScenarioNet pickles")
    ap.add_argument("--work", default="runs/pgp", help="training states, caches, results")
    ap.add_argument("--weights-out", default=str(WEIGHTS), help="the weights folder to write")
    ap.add_argument("--json", default=None, help="result file (default WORK/results.json)")
    ap.add_argument("--limit-files", type=int, default=None, help="read at most this many files")
    ap.add_argument("--max-windows", type=int, default=None,
                    help="use at most this many windows per part (for quick runs)")
    ap.add_argument("--train-fraction", type=float, default=0.8)
    ap.add_argument("--pgp-stride", type=int, default=1,
                    help="2 Hz steps between PGP training windows")
    ap.add_argument("--cache-stride", type=int, default=2,
                    help="2 Hz steps between the windows cached for the TRNet head")
    ap.add_argument("--heldout-stride", type=int, default=2)
    ap.add_argument("--pgp-epochs", type=int, default=20)
    ap.add_argument("--pgp-batch-size", type=int, default=32)
    ap.add_argument("--pgp-lr", type=float, default=1e-3)
    ap.add_argument("--train-samples", type=int, default=200,
                    help="traversal/latent samples per agent while training PGP (official 1000)")
    ap.add_argument("--eval-samples", type=int, default=1000,
                    help="samples per agent when caching and evaluating (official 1000)")
    ap.add_argument("--no-flips", action="store_true", help="no random horizontal flips")
    ap.add_argument("--head-epochs", type=int, default=30)
    ap.add_argument("--head-batch-size", type=int, default=8)
    ap.add_argument("--head-lr", type=float, default=5e-4)
    ap.add_argument("--max-tube-points", type=int, default=64)
    ap.add_argument("--max-agents", type=int, default=64, help="agents per window (PGP runs "
                    "once per agent: targets first, then the nearest)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-cli-windows", action="store_true",
                    help="skip the evaluation on the windows trnet eval reads")
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    return ap.parse_args(argv)


# --------------------------------------------------------------------------------------------
# Data
# --------------------------------------------------------------------------------------------
def read_nuscenes(data: str, limit: int | None, past: int, future: int,
                  **options: Any) -> tuple[list[Scene], dict]:
    """nuScenes windows of ``data`` (other datasets counted and left out) and a skip summary."""
    scenes, report = load_scenes(f"scenarionet:{data}", past=past, future=future, limit=limit,
                                 progress=False, **options)
    other = Counter(s.meta.get("dataset", "?") for s in scenes if s.meta.get("dataset") != DATASET)
    kept = [s for s in scenes if s.meta.get("dataset") == DATASET]
    if not kept:
        raise ValueError(f"{data}: no {DATASET} windows (datasets found: {dict(other)})")
    return kept, {"reader": report.to_dict(),
                  "windows_of_other_datasets_left_out": dict(other)}


def every(windows: Sequence[Scene], stride: int) -> list[Scene]:
    """The windows starting every ``stride`` 2 Hz steps (from windows read at stride 1)."""
    return [w for w in windows
            if (w.meta["source_start_step"] // w.meta["subsample"]) % stride == 0]


def split_by_scene(windows: Sequence[Scene], fraction: float) -> tuple[list[Scene], list[Scene]]:
    n_groups = len({split_key(w) for w in windows})
    n_train = round(n_groups * fraction)
    if not 0 < n_train < n_groups:
        raise ValueError(f"--train-fraction {fraction}: {n_groups} scenes give {n_train} "
                         f"training scenes; expected at least one scene on each side")
    return split_scenes(windows, n_train)


def cap(items: list, n: int | None) -> list:
    return items if n is None else items[:n]


def scene_names(windows: Sequence[Scene]) -> list[str]:
    return sorted({split_key(w) for w in windows})


# --------------------------------------------------------------------------------------------
# Training PGP
# --------------------------------------------------------------------------------------------
def target_samples(windows: Sequence[Scene], cfg: PGPInputConfig) -> tuple[list, Counter]:
    """One PGP sample per target vehicle of each window (its future is complete: the reader's
    targets are valid over the whole window)."""
    samples, stats = [], Counter()
    for w in windows:
        prepared = prepare_scene(w, cfg)
        for a in w.target_indices:
            s = build_sample(w, int(a), cfg, prepared)
            stats.update(s.stats)
            if not s.future_valid.all():
                stats["left_out:future_incomplete"] += 1
                continue
            samples.append(s)
    stats["samples"] = len(samples)
    return samples, stats


def flip_horizontal(inputs: dict, ground_truth: dict, flip: torch.Tensor) -> tuple[dict, dict]:
    """Mirror the rows ``flip`` ``[B]`` across the agent's y axis, as the official
    ``random_flips`` augmentation: negate x and the yaw rate of the target and the neighbours,
    x and the yaw of the lane poses, and x of the ground-truth future. Returns new dicts."""
    def negate(t: torch.Tensor, cols: Sequence[int]) -> torch.Tensor:
        sign = torch.ones(t.shape[-1], dtype=t.dtype)
        sign[list(cols)] = -1
        shape = (-1,) + (1,) * (t.dim() - 1)
        return torch.where(flip.view(shape), t * sign, t)

    sur = inputs["surrounding_agent_representation"]
    mp = inputs["map_representation"]
    out = {**inputs,
           "target_agent_representation": negate(inputs["target_agent_representation"], (0, 4)),
           "surrounding_agent_representation": {**sur,
                                                "vehicles": negate(sur["vehicles"], (0, 4)),
                                                "pedestrians": negate(sur["pedestrians"], (0, 4))},
           "map_representation": {**mp, "lane_node_feats": negate(mp["lane_node_feats"], (0, 2))}}
    return out, {**ground_truth, "traj": negate(ground_truth["traj"], (0,))}


@contextlib.contextmanager
def num_samples(model: PGP, n: int) -> Iterator[None]:
    """Draw ``n`` traversal/latent samples per agent inside the block (no parameter depends on
    the number; the saved config keeps its own)."""
    agg, dec = model.aggregator, model.decoder
    saved = agg.num_samples, dec.num_samples
    agg.num_samples = dec.num_samples = n
    try:
        yield
    finally:
        agg.num_samples, dec.num_samples = saved


def train_pgp(model: PGP, samples: list, out_dir: Path, args: argparse.Namespace) -> list[dict]:
    """PGP's recipe (AdamW lr 1e-3, weight decay 0.01, gradient clip 10, batch 32, random
    flips, ``min_ade_10 + 0.5 pi_bc``) through :func:`trnet.train.fit`, with a cosine schedule."""
    loss = PGPLoss()
    tcfg = TrainConfig(epochs=args.pgp_epochs, batch_size=args.pgp_batch_size, lr=args.pgp_lr,
                       weight_decay=0.01, grad_clip=10.0, seed=args.seed)

    def batches(epoch: int, rank: int, world: int) -> Iterator[tuple[dict, dict]]:
        order = epoch_indices(len(samples), epoch, tcfg.seed, rank, world)
        g = torch.Generator().manual_seed(tcfg.seed * 7919 + epoch)
        for k in range(0, len(order), tcfg.batch_size):
            inputs, gt = collate_pgp([samples[i] for i in order[k:k + tcfg.batch_size]])
            if not args.no_flips:
                flip = torch.rand(len(gt["traj"]), generator=g) < 0.5
                inputs, gt = flip_horizontal(inputs, gt, flip)
            yield inputs, gt

    def loss_fn(m: torch.nn.Module, batch: tuple[dict, dict]) -> dict:
        inputs, gt = batch
        out = loss(m(inputs), gt)
        return {k: out[k] for k in ("total", "min_ade_k", "pi_bc")}

    steps = -(-len(samples) // tcfg.batch_size)
    with num_samples(model, args.train_samples):
        result = fit(model, loss_fn, batches, steps, out_dir, tcfg, resume=False,
                     progress=not args.quiet, count=lambda b: len(b[1]["traj"]))
    return result.history


# --------------------------------------------------------------------------------------------
# The job
# --------------------------------------------------------------------------------------------
def main(argv: Sequence[str] | None = None) -> dict:
    args = parse_args(argv)
    torch.set_num_threads(1)
    work, wout = Path(args.work), Path(args.weights_out)
    for sub in ("pgp_train", "first_stage", "cache_train", "cache_heldout", "head"):
        shutil.rmtree(work / sub, ignore_errors=True)      # every run starts afresh
    times: dict[str, float] = {}
    t_all = t = time.time()

    # 1-2. windows, split by scene
    windows, skips = read_nuscenes(args.data, args.limit_files, PAST, FUTURE, rate_hz=RATE_HZ,
                                   stride=1)
    train_all, held_all = split_by_scene(windows, args.train_fraction)
    pgp_windows = cap(every(train_all, args.pgp_stride), args.max_windows)
    cache_windows = cap(every(train_all, args.cache_stride), args.max_windows)
    held_windows = cap(every(held_all, args.heldout_stride), args.max_windows)
    counts = {"train_scenes": scene_names(train_all), "heldout_scenes": scene_names(held_all),
              "pgp_train_windows": len(pgp_windows), "head_train_windows": len(cache_windows),
              "heldout_windows": len(held_windows),
              "head_train_targets": sum(len(w.target_indices) for w in cache_windows),
              "heldout_targets": sum(len(w.target_indices) for w in held_windows)}
    cfg = PGPInputConfig()
    samples, sample_stats = target_samples(pgp_windows, cfg)
    counts["pgp_train_samples"] = len(samples)
    if not samples:
        raise ValueError("no PGP training sample (no target with a complete future)")
    print(json.dumps(counts, indent=1), file=sys.stderr)
    times["data"] = time.time() - t

    # 3. PGP
    t = time.time()
    torch.manual_seed(args.seed)
    n = args.eval_samples
    model = PGP(PGPConfig(aggregator=AggregatorConfig(num_samples=n),
                          decoder=DecoderConfig(num_samples=n)))
    pgp_history = train_pgp(model, samples, work / "pgp_train", args)
    model.eval()
    options = {"score_source": "cluster_size", "seed": args.seed, "max_agents": args.max_agents,
               "history_s": HISTORY_S, "mode_order": "score"}
    save_first_stage(model, work / "first_stage", **options)
    times["pgp_train"] = time.time() - t

    # 4. caches, through the saved first stage as trnet eval loads it
    t = time.time()
    first = load_first_stage(work / "first_stage")
    training_jobs.build_cache(first, cache_windows, work / "cache_train", batch_size=8,
                     meta={"split": "train"}, progress=not args.quiet)
    training_jobs.build_cache(first, held_windows, work / "cache_heldout", batch_size=8,
                     meta={"split": "heldout"}, progress=not args.quiet)
    train_cache = ProposalCache(work / "cache_train")
    held_cache = ProposalCache(work / "cache_heldout")
    times["cache"] = time.time() - t

    # 5. the TRNet head
    t = time.time()
    hcfg = training_jobs.head_config_for(train_cache, max_tube_points=args.max_tube_points)
    head = training_jobs.train_head(train_cache, work / "head", hcfg,
                           TrainConfig(epochs=args.head_epochs, batch_size=args.head_batch_size,
                                       lr=args.head_lr, seed=args.seed),
                           progress=not args.quiet, resume=False)
    times["head_train"] = time.time() - t

    # 6. evaluation and the weights folder
    t = time.time()
    results: dict[str, Any] = {
        "heldout": ev.evaluate_cache(head, held_cache, convention="nuscenes", ks=KS),
        "train": ev.evaluate_cache(head, train_cache, convention="nuscenes", ks=KS)}
    write_weights(wout, model, head, options, args, counts)
    if not args.no_cli_windows:
        cli_windows, _ = read_nuscenes(args.data, args.limit_files, CLI_PAST, CLI_FUTURE)
        held_names = set(counts["heldout_scenes"])
        cli_windows = cap([w for w in cli_windows if split_key(w) in held_names],
                          args.max_windows)
        counts["heldout_cli_windows"] = len(cli_windows)
        back = load_named("pgp", wout / "first_stage")
        results["heldout_cli_windows"] = ev.evaluate_two_stage(
            back, TRNet.from_pretrained(wout / "trnet"), cli_windows, convention="nuscenes",
            ks=KS, progress=False)
    times["eval"] = time.time() - t
    times["total"] = time.time() - t_all

    out = {"data": str(args.data), "counts": counts, "pgp_training_samples": dict(sample_stats),
           "skips": skips, "settings": {k: v for k, v in vars(args).items()},
           "pgp_history": pgp_history, "timings_s": times, **results}
    path = Path(args.json) if args.json else work / "results.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(out, indent=2) + "\n")
    for name in ("heldout", "heldout_cli_windows", "train"):
        if name in results:
            print(f"\n== {name} ==\n{ev.format_table(results[name])}")
    print(f"\ntimings (s): {json.dumps({k: round(v, 1) for k, v in times.items()})}")
    print(f"wrote {path} and {wout}")
    return out


def write_weights(wout: Path, model: PGP, head: TRNet, options: dict,
                  args: argparse.Namespace, counts: dict) -> None:
    """The lead's weights-folder layout: ``weights.json``, ``first_stage/``, ``trnet/``."""
    wout.mkdir(parents=True, exist_ok=True)
    for sub in ("first_stage", "trnet"):
        shutil.rmtree(wout / sub, ignore_errors=True)
    save_first_stage(model, wout / "first_stage", **options)
    head.save_pretrained(wout / "trnet")
    weights.write_weights_info(wout, {
        "adapter": "pgp", "past": CLI_PAST, "future": CLI_FUTURE, "map": None,
        "data": "ScenarioNet nuScenes v1.0-mini, training scenes "
                + ", ".join(counts["train_scenes"]),
        "epochs": {"pgp": args.pgp_epochs, "trnet": args.head_epochs},
        "windows": "past/future are steps at the files' 10 Hz: 95-step windows starting at "
                   "keyframes; the first stage keeps 3 s of past and PGP's 12 steps (6 s at "
                   "2 Hz) of future",
        "heldout_scenes": counts["heldout_scenes"],
        "licence": "trained on nuScenes data (nuScenes terms of use, non-commercial)"})


if __name__ == "__main__":
    main()
