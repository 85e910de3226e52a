"""``trnet demo``: the main job on an embedded default, with no download.

1. Loads the bundled simulated scenes (``trnet/assets/demo/scenes``, made by ``trnet data sim``)
   and the bundled weights of the built-in predictor and a TRNet head
   (``trnet/assets/demo/weights``), both trained here on those scenes' training split.
2. Refines the held-out scenes and prints the before/after table (argoverse convention).
3. Writes ``demo.png``: map, histories, ground truth, proposals, refined trajectories and the tube
   of the best mode, for the first held-out targets; and ``results.json``.

``--train`` retrains both stages from scratch on the training split (about 17 minutes on one
shared core)
and writes the new weights to ``OUT/weights``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import torch

from trnet import jobs
from trnet.atomic import atomic_write_text
from trnet.baseline import BaselineConfig
from trnet.cache import ProposalCache
from trnet.data.sources import split_scenes
from trnet.data.store import load_scenes_dir
from trnet.model import TRNet
from trnet.train import TrainConfig

ASSETS = Path(__file__).resolve().parent / "assets" / "demo"
TRAIN_FRACTION = 0.8
FIRST_EPOCHS = 30
HEAD_EPOCHS = 30
MAX_AGENTS = 24
HEAD_OPTIONS = {"max_tube_points": 64}  # bounds the cost: ~9 targets per simulated scene


def demo_split(scenes_dir: Path = ASSETS / "scenes"):  # type: ignore[no-untyped-def]
    scenes, report = load_scenes_dir(scenes_dir)
    from trnet.data.sources import split_key

    n_groups = len({split_key(s) for s in scenes})
    train, held = split_scenes(scenes, int(round(n_groups * TRAIN_FRACTION)))
    return train, held, report


def train_demo(train, held, out: Path, epochs: int | None = None,  # type: ignore[no-untyped-def]
               progress: bool = True, first_stage: bool = True) -> Path:
    """Train both stages on ``train`` (only the head with ``first_stage=False``); returns the
    weights folder."""
    weights = out / "weights"
    past, future = 20, 30
    bcfg = BaselineConfig(past=past, horizon=future)
    if first_stage:
        jobs.train_baseline(train, weights, bcfg,
                            TrainConfig(epochs=epochs or FIRST_EPOCHS, batch_size=32),
                            max_agents=MAX_AGENTS, progress=progress, resume=False)

    def train_fold(scenes, work: Path):  # type: ignore[no-untyped-def]
        if not (work / "first_stage" / "baseline.safetensors").is_file():
            jobs.train_baseline(scenes, work, bcfg,
                                TrainConfig(epochs=epochs or FIRST_EPOCHS, batch_size=32),
                                max_agents=MAX_AGENTS, progress=progress, resume=True)
        return jobs.baseline_first_stage(work / "first_stage", max_agents=MAX_AGENTS)

    # The head trains on out-of-fold proposals (see jobs.build_out_of_fold_cache): on 240
    # scenes the first stage fits its training scenes far better than new ones.
    cache = ProposalCache(jobs.build_out_of_fold_cache(train, train_fold, out / "oof",
                                                       progress=progress))
    jobs.train_head(cache, weights, jobs.head_config_for(cache, **HEAD_OPTIONS),
                    TrainConfig(epochs=epochs or HEAD_EPOCHS, batch_size=32), progress=progress,
                    resume=False)
    jobs.write_weights_info(weights, {"adapter": "baseline", "past": past, "future": future,
                                      "map": None, "max_agents": MAX_AGENTS,
                                      "data": "bundled highway-env scenes, training split",
                                      "head_training": "out-of-fold proposals, 2 folds",
                                      "epochs": epochs or FIRST_EPOCHS})
    return weights


def run(out_dir: str | Path = "trnet-demo", train: bool = False, epochs: int | None = None,
        scenes_dir: Path | None = None, weights_dir: Path | None = None,
        max_examples: int = 4, progress: bool = True) -> dict:
    t0 = time.time()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    train_s, held_s, report = demo_split(scenes_dir or ASSETS / "scenes")
    print(f"bundled scenes: {len(train_s)} train / {len(held_s)} held out ({report.summary()})")
    weights = Path(weights_dir or ASSETS / "weights")
    if train:
        weights = train_demo(train_s, held_s, out, epochs=epochs, progress=progress)
    elif not (weights / "trnet" / "trnet.safetensors").is_file():
        raise FileNotFoundError(f"{weights}: no bundled weights; run `trnet demo --train`")
    first = jobs.baseline_first_stage(weights / "first_stage", max_agents=MAX_AGENTS)
    head = TRNet.from_pretrained(weights / "trnet")
    result = jobs.evaluate_two_stage(first, head, held_s, progress=progress)
    result["weights"] = str(weights)
    print(jobs.format_table(result))
    atomic_write_text(out / "results.json", json.dumps(result, indent=2) + "\n")
    png = draw(first, head, held_s[:max_examples], out / "demo.png")
    print(f"wrote {out / 'results.json'} and {png} ({time.time() - t0:.0f} s)")
    return result


@torch.no_grad()
def draw(first, head: TRNet, scenes, path: Path) -> Path:  # type: ignore[no-untyped-def]
    from trnet.viz import plot_examples

    batch = first.make_batch(scenes)
    first.predictor.eval()
    head.eval()
    p, scene = first.adapter(first.predictor, batch)
    r = head(p, scene)
    items = []
    for b in range(len(scenes)):
        n = int(batch.target_mask[b].nonzero()[0])
        pm = scene.point_mask[b]
        items.append(dict(
            history=batch.history[b].numpy(), history_mask=batch.history_mask[b].numpy(),
            target=n, future=batch.future[b, n].numpy(),
            proposals=p.trajectories[b, n].numpy(), proposal_scores=p.scores[b, n].numpy(),
            refined=r.trajectories[b, n].numpy(), refined_scores=r.scores[b, n].numpy(),
            points=scene.points[b][pm].numpy(), title=f"{batch.scene_ids[b]} (agent {n})"))
    return plot_examples(items, path, head.config.stage_tube_radius(0),
                         suptitle="TRNet refinement on held-out simulated scenes")
