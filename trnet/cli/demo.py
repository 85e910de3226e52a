"""``trnet demo``: the main job on bundled real scenes, with no download.

By default (real Argoverse 1 scenes):

1. Loads 300 Argoverse 1 sequences that no bundled weights were trained or selected on (the
   first 300 of the 500 held out, in id order, with their navigation-map crops;
   ``trnet/assets/av1/heldout.safetensors``, :mod:`trnet.data.compact`), and the bundled
   HiVT-64 first stage and TRNet head (``trnet/assets/hivt``, the same folder as
   ``examples/hivt/weights``).
2. Refines every target and prints the before/after table with the paired bootstrap.
3. Writes ``results.json`` and ``demo.png`` into ``--out`` (default ``./trnet-demo``).

The picture (:func:`trnet.evaluation.pictures.plot_changes`) carries the headline (minFDE6 before
and after, the change and its paired-bootstrap 95% interval) and four panels chosen by one fixed
rule, stated on the figure, so that both directions of the change are shown as they occur:

* top row, improvements: the target whose minFDE6 dropped most, and the median target among
  those improved by more than :data:`VISIBLE` metres;
* bottom row, degradations: the target whose minFDE6 rose most, and the median target among
  those worsened by more than :data:`VISIBLE` metres;

(the median by the size of the change; for an even count the middle one nearer zero; none for a
group of one), with the counts of targets better, worse and within :data:`VISIBLE` metres. A row
whose group is empty says so instead of showing a target. Each panel is zoomed on the endpoints
(the whole scene is in the overview beside it), and framed and labelled green ("better by
2.44 m") or red ("worse by 0.31 m").

The picture needs matplotlib (``pip install 'trnet[viz]'``). Without it the demo says so in one
line *before* the evaluation, then runs it and writes the table and ``results.json`` but no
``demo.png`` (``results.json`` then has ``"picture": null``): the numbers are the demo's result,
the picture illustrates them.

The data are Argoverse 1 (CC BY-NC-SA 4.0) with navigation maps from OpenStreetMap (CC BY-NC 4.0);
see ``trnet/assets/av1/LICENSE.md``. The code stays Apache-2.0.

``--sim`` runs the same on the bundled simulated scenes (``trnet/assets/demo``: the built-in
predictor and a head trained on their training split); ``--sim --train`` retrains both stages
from scratch on that split (about 17 minutes on one shared core) and writes the new weights to
``OUT/weights``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from trnet.adapters.baseline import BaselineConfig
from trnet.adapters.baseline import load_first_stage as baseline_first_stage
from trnet.data.sources import split_scenes
from trnet.data.store import load_scenes_dir
from trnet.evaluation import evaluators as ev
from trnet.io import weights as weights_info
from trnet.io.atomic import atomic_write_text
from trnet.io.cache import ProposalCache
from trnet.model.trnet import TRNet
from trnet.training import jobs as training_jobs
from trnet.training.loop import TrainConfig

ASSETS = Path(__file__).resolve().parent.parent / "assets" / "demo"  # trnet/assets/demo
AV1_SCENES = ASSETS.parent / "av1" / "heldout.safetensors"
HIVT_WEIGHTS = ASSETS.parent / "hivt"
VISIBLE = 0.5  # metres: a change of minFDE6 the picture's "median" panels count as visible
TRAIN_FRACTION = 0.8
FIRST_EPOCHS = 30
HEAD_EPOCHS = 30
MAX_AGENTS = 24
HEAD_OPTIONS = {"max_tube_points": 64}  # bounds the cost: ~9 targets per simulated scene


def demo_split(scenes_dir: Path = ASSETS / "scenes"):  # type: ignore[no-untyped-def]
    scenes, report = load_scenes_dir(scenes_dir)
    from trnet.data.sources import split_key

    n_groups = len({split_key(s) for s in scenes})
    train, held = split_scenes(scenes, round(n_groups * TRAIN_FRACTION))
    return train, held, report


def train_demo(train, held, out: Path, epochs: int | None = None,  # type: ignore[no-untyped-def]
               progress: bool = True, first_stage: bool = True) -> Path:
    """Train both stages on ``train`` (only the head with ``first_stage=False``); returns the
    weights folder."""
    weights = out / "weights"
    past, future = 20, 30
    bcfg = BaselineConfig(past=past, horizon=future)
    if first_stage:
        training_jobs.train_baseline(train, weights, bcfg,
                                     TrainConfig(epochs=epochs or FIRST_EPOCHS, batch_size=32),
                                     max_agents=MAX_AGENTS, progress=progress, resume=False)

    def train_fold(scenes, work: Path):  # type: ignore[no-untyped-def]
        if not (work / "first_stage" / "baseline.safetensors").is_file():
            training_jobs.train_baseline(scenes, work, bcfg,
                                         TrainConfig(epochs=epochs or FIRST_EPOCHS,
                                                     batch_size=32),
                                         max_agents=MAX_AGENTS, progress=progress, resume=True)
        return baseline_first_stage(work / "first_stage", max_agents=MAX_AGENTS)

    # The head trains on out-of-fold proposals (see training_jobs.build_out_of_fold_cache): on 240
    # scenes the first stage fits its training scenes far better than new ones.
    cache = ProposalCache(training_jobs.build_out_of_fold_cache(train, train_fold, out / "oof",
                                                                progress=progress))
    training_jobs.train_head(cache, weights,
                             training_jobs.head_config_for(cache, **HEAD_OPTIONS),
                             TrainConfig(epochs=epochs or HEAD_EPOCHS, batch_size=32),
                             progress=progress, resume=False)
    weights_info.write_weights_info(weights, {"adapter": "baseline", "past": past,
                                              "future": future, "map": None,
                                              "max_agents": MAX_AGENTS,
                                              "data": "bundled highway-env scenes, training split",
                                              "head_training": "out-of-fold proposals, 2 folds",
                                              "epochs": epochs or FIRST_EPOCHS})
    return weights


def run(out_dir: str | Path = "trnet-demo", sim: bool = False, train: bool = False,
        epochs: int | None = None, scenes_dir: Path | None = None,
        weights_dir: Path | None = None, progress: bool = True) -> dict:
    """The demo; returns the result dict (also written to ``OUT/results.json``)."""
    if train and not sim:
        raise ValueError("trnet demo --train: retraining needs the training scenes, which only "
                         "the simulated set bundles; use `trnet demo --sim --train`")
    t0 = time.time()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if sim:
        train_s, held_s, report = demo_split(scenes_dir or ASSETS / "scenes")
        print(f"bundled simulated scenes: {len(train_s)} train / {len(held_s)} held out "
              f"({report.summary()})")
        weights = Path(weights_dir or ASSETS / "weights")
        if train:
            weights = train_demo(train_s, held_s, out, epochs=epochs, progress=progress)
        elif not (weights / "trnet" / "trnet.safetensors").is_file():
            raise FileNotFoundError(f"{weights}: no bundled weights; run `trnet demo --sim "
                                    f"--train`")
        first = baseline_first_stage(weights / "first_stage", max_agents=MAX_AGENTS)
        title = "TRNet refinement on held-out simulated scenes"
    else:
        from trnet.adapters.hivt import load_first_stage
        from trnet.data.compact import load_compact

        held_s, report = load_compact(scenes_dir or AV1_SCENES)
        print(f"bundled Argoverse 1 held-out sequences: {len(held_s)} "
              f"(CC BY-NC-SA 4.0; maps CC BY-NC 4.0 / OpenStreetMap)")
        weights = Path(weights_dir or HIVT_WEIGHTS)
        first = load_first_stage(weights / "first_stage")
        title = "HiVT-64 + TRNet on held-out Argoverse 1 sequences"
    head = TRNet.from_pretrained(weights / "trnet")
    missing = picture_unavailable()
    if missing:
        print(f"trnet demo: no demo.png: {missing}; the table and results.json only")
    panels = None if missing else Panels()
    result = ev.evaluate_two_stage(first, head, held_s, progress=progress,
                                   on_batch=None if panels is None else panels.collect)
    result["weights"] = str(weights)
    result["data"] = "simulated" if sim else "av1"
    print(ev.format_table(result))
    png = None
    if panels is not None:
        png = panels.draw(out / "demo.png", head.config.stage_tube_radius(0), title, result)
    result["panels"] = [] if panels is None else panels.chosen
    result["picture"] = None if png is None else str(png)
    result["seconds"] = time.time() - t0
    atomic_write_text(out / "results.json", json.dumps(result, indent=2) + "\n")
    wrote = f"{out / 'results.json'}" + (f" and {png}" if png is not None else "")
    print(f"wrote {wrote} ({result['seconds']:.0f} s)")
    return result


def picture_unavailable() -> str | None:
    """Why ``demo.png`` cannot be drawn (matplotlib is missing), or ``None``; checked before the
    evaluation so that the message comes first."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return "the picture needs matplotlib: pip install 'trnet[viz]'"
    return None


def headline(result: dict) -> str:
    """``minFDE6 2.035 m → 1.928 m (-5.3%, paired bootstrap 95% CI [-8.4%, -2.1%]) over 300
    held-out targets`` from a result dict of the evaluators."""
    k = result["k"]
    a, b = result["first_stage"]["minFDE"], result["refined"]["minFDE"]
    text = f"minFDE{k} {a:.3f} m → {b:.3f} m ({(b - a) / a * 100:+.1f}%"
    paired = result.get("paired", {}).get("minFDE")
    if paired:
        lo, hi = paired["ci"]
        text += (f", paired bootstrap 95% CI [{lo * 100:+.1f}%, {hi * 100:+.1f}%], "
                 f"P(no gain) {paired['p_no_gain']:.3f}")
    return text + f") over {result['num_samples']} held-out targets"


class Panels:
    """Collects every refined target of a run (``collect`` is ``evaluate_batches``'s
    ``on_batch``), then draws the panels chosen by the rule of the module docstring: the largest
    improvement and the median of the targets improved by more than :data:`VISIBLE` metres, the
    largest degradation and the median of those worsened by more than :data:`VISIBLE` metres (in
    minFDE over the modes)."""

    def __init__(self) -> None:
        self.items: list[dict] = []
        self.chosen: list[dict] = []

    def collect(self, batch, p, scene, r) -> None:  # type: ignore[no-untyped-def]
        from trnet.evaluation.pictures import min_fde

        for b, n in p.target_mask.nonzero().tolist():
            if not bool(batch.future_mask[b, n].all()):
                continue  # a panel needs the whole ground truth
            pm = scene.point_mask[b]
            item = {
                "history": batch.history[b].numpy(),
                "history_mask": batch.history_mask[b].numpy(),
                "target": n, "future": batch.future[b, n].numpy(),
                "proposals": p.trajectories[b, n].numpy(),
                "proposal_scores": p.scores[b, n].numpy(),
                "refined": r.trajectories[b, n].numpy(), "refined_scores": r.scores[b, n].numpy(),
                "points": scene.points[b][pm].numpy(),
                "title": f"scene {batch.scene_ids[b]}, agent {n}"}
            item["change"] = (min_fde(item["refined"], item["future"])
                              - min_fde(item["proposals"], item["future"]))
            self.items.append(item)

    def choose(self) -> tuple[list[tuple[int | None, str]], dict[str, int]]:
        """``[(item index or None, label)]`` in panel order, and the counts of targets better,
        worse and within :data:`VISIBLE` metres."""
        change = [it["change"] for it in self.items]
        better = sorted((i for i, c in enumerate(change) if c < -VISIBLE), key=change.__getitem__)
        worse = sorted((i for i, c in enumerate(change) if c > VISIBLE),
                       key=change.__getitem__, reverse=True)
        counts = {"targets": len(change), "better": len(better), "worse": len(worse),
                  "within": len(change) - len(better) - len(worse)}
        picks: list[tuple[int | None, str]] = []
        for group, word in ((better, "improvement"), (worse, "degradation")):
            if not group:
                picks += [(None, f"no target with a {word} above {VISIBLE:g} m")]
                continue
            picks.append((group[0], f"largest {word}"))
            if len(group) > 1:  # the median (even count: the middle one nearer zero)
                picks.append((group[len(group) // 2],
                              f"median {word} (of {len(group)} above {VISIBLE:g} m)"))
        return picks, counts

    def draw(self, path: Path, tube_radius: float, title: str, result: dict) -> Path:
        from trnet.evaluation.pictures import plot_changes

        picks, counts = self.choose()
        panels: list[dict] = []
        for i, label in picks:
            if i is None:
                panels.append({"empty": label})
                self.chosen.append({"scene": None, "label": label, "minFDE_change_m": None})
                continue
            item = {k: v for k, v in self.items[i].items() if k != "change"}
            panels.append({**item, "label": label})
            self.chosen.append({"scene": item["title"], "label": label,
                                "minFDE_change_m": float(self.items[i]["change"])})
        caption = (f"Panels by a fixed rule. Top: the largest improvement in minFDE6, and the "
                   f"median of the {counts['better']} targets better by more than {VISIBLE:g} m."
                   f"\nBottom: the largest degradation, and the median of the {counts['worse']} "
                   f"targets worse by more than {VISIBLE:g} m ({counts['within']} of "
                   f"{counts['targets']} targets changed by less).\nEach panel is zoomed on the "
                   "endpoints and framed green (better) or red (worse); the whole scene is beside "
                   "it, the zoom boxed.")
        return plot_changes(panels, path, tube_radius, title=title, headline=headline(result),
                            caption=caption)
