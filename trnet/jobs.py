"""The pipeline as functions: train a first stage, cache its proposals, train a head, evaluate.

The CLI (:mod:`trnet.cli`), the demo and the examples are thin layers over these.

Weights folder layout (what ``--weights DIR`` means everywhere)::

    DIR/weights.json     {"adapter": "baseline"|"hivt"|"pgp", "past", "future", "map", ...}
    DIR/first_stage/     the first stage's own safetensors + JSON config
    DIR/trnet/           trnet.safetensors + trnet_config.json (TRNet.save_pretrained)
"""

from __future__ import annotations

import hashlib
import importlib
import json
import math
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch
from torch import nn

from trnet.baseline import BaselineAdapter, BaselineConfig, BaselinePredictor
from trnet.cache import CachedBatch, ProposalCache, cache_first_stage
from trnet.checkpoint import atomic_write_text
from trnet.config import TRNetConfig
from trnet.data.batch import collate
from trnet.data.scene import Scene
from trnet.metrics import ForecastMetrics
from trnet.model import TRNet
from trnet.train import TrainConfig, epoch_indices, fit

WEIGHTS_JSON = "weights.json"


# --------------------------------------------------------------------------------------------
# First stages by name
# --------------------------------------------------------------------------------------------
class FirstStage:
    """A loaded first stage: the module, its adapter, and how to batch scenes for it."""

    def __init__(self, predictor: nn.Module, adapter: Any,
                 make_batch: Callable[[Sequence[Scene]], Any]) -> None:
        self.predictor, self.adapter, self.make_batch = predictor, adapter, make_batch


def baseline_first_stage(directory: str | Path | None = None, predictor: nn.Module | None = None,
                         past: int = 20, future: int = 30, max_agents: int = 64) -> FirstStage:
    pred = predictor if predictor is not None else BaselinePredictor.load(directory)  # type: ignore
    c = pred.config  # type: ignore[attr-defined]
    return FirstStage(pred, BaselineAdapter(),
                      lambda scenes: collate(scenes, c.past, c.horizon, max_agents=max_agents))


def cv_first_stage(directory: str | Path | None = None, past: int = 20, future: int = 30,
                   max_agents: int = 64, dt: float = 0.1) -> FirstStage:
    """The constant-velocity floor (:mod:`trnet.constant_velocity`) for windows of ``past`` and
    ``future`` steps of ``dt`` seconds: no weights, so ``directory`` is ignored."""
    from trnet.constant_velocity import (
        ConstantVelocity,
        ConstantVelocityAdapter,
        ConstantVelocityConfig,
    )

    cv = ConstantVelocity(ConstantVelocityConfig(past=past, horizon=future, dt=dt))
    return FirstStage(cv, ConstantVelocityAdapter(),
                      lambda scenes: collate(scenes, past, future, max_agents=max_agents))


FIRST_STAGES = {
    "baseline": ("trnet.jobs", "baseline_first_stage"),
    "cv": ("trnet.jobs", "cv_first_stage"),
    "hivt": ("trnet.adapters.hivt", "load_first_stage"),
    "pgp": ("trnet.adapters.pgp", "load_first_stage"),
}


def load_first_stage(name: str, directory: str | Path | None) -> FirstStage:
    """A first stage by name: a bundled one (:data:`FIRST_STAGES`), or your own as an import
    path ``"package.module:function"``, where ``function(directory) -> FirstStage`` builds it
    from its weights folder (``directory``, ``None`` when no ``--weights`` was given)."""
    if ":" in name:
        module, _, fn = name.partition(":")
        try:
            loader = getattr(importlib.import_module(module), fn)
        except (ImportError, AttributeError) as e:
            raise ImportError(f"--adapter {name}: cannot import {fn!r} from {module!r} ({e}); "
                              "expected MODULE:CALLABLE with CALLABLE(weights_dir) -> "
                              "trnet.jobs.FirstStage") from e
        first = loader(directory)
        if not isinstance(first, FirstStage):
            raise TypeError(f"--adapter {name}: expected {fn}(weights_dir) to return a "
                            f"trnet.jobs.FirstStage, got {type(first).__name__}")
        return first
    if name not in FIRST_STAGES:
        raise ValueError(f"--adapter: expected one of {sorted(FIRST_STAGES)} or MODULE:CALLABLE, "
                         f"got {name!r}")
    module, fn = FIRST_STAGES[name]
    try:
        loader = getattr(importlib.import_module(module), fn)
    except (ImportError, AttributeError) as e:
        raise ImportError(f"--adapter {name}: {module}.{fn} is not available ({e})") from e
    return loader(directory)


def read_weights_info(directory: str | Path) -> dict:
    path = Path(directory) / WEIGHTS_JSON
    if not path.is_file():
        raise FileNotFoundError(f"{path}: not a trnet weights folder (expected {WEIGHTS_JSON}, "
                                "first_stage/ and trnet/)")
    return json.loads(path.read_text())


def write_weights_info(directory: str | Path, info: dict) -> None:
    atomic_write_text(Path(directory) / WEIGHTS_JSON, json.dumps(info, indent=2) + "\n")


def check_map_requirement(info: dict, map_spec: str | None, weights: str | Path) -> None:
    """A weights folder trained with a map needs that map at evaluation time."""
    need = info.get("map")
    if need and not map_spec:
        raise ValueError(f"{Path(weights) / WEIGHTS_JSON}: these weights were trained with a "
                         f"{need} map; pass --map {need}:MAPDIR (the Python API: map_spec=...)")
    if not need and map_spec:
        raise ValueError(f"{Path(weights) / WEIGHTS_JSON}: these weights were trained without a "
                         f"map; drop --map {map_spec}")


# --------------------------------------------------------------------------------------------
# Batching scenes
# --------------------------------------------------------------------------------------------
def chunks(items: Sequence[Any], size: int) -> Iterator[Sequence[Any]]:
    for k in range(0, len(items), size):
        yield items[k:k + size]


def scene_batches(scenes: Sequence[Scene], make_batch: Callable[[Sequence[Scene]], Any],
                  batch_size: int, indices: Sequence[int] | None = None) -> Iterator[Any]:
    idx = list(range(len(scenes))) if indices is None else list(indices)
    for part in chunks(idx, batch_size):
        yield make_batch([scenes[i] for i in part])


# --------------------------------------------------------------------------------------------
# Jobs
# --------------------------------------------------------------------------------------------
def train_baseline(scenes: Sequence[Scene], out_dir: str | Path, bcfg: BaselineConfig,
                   tcfg: TrainConfig, max_agents: int = 64, progress: bool = True,
                   resume: bool = True, allow_extend: bool = False) -> BaselinePredictor:
    """Train the built-in predictor on ``scenes``; its weights go to ``out_dir/first_stage``.
    A resume must be the same run (scene ids, predictor and training config)."""
    torch.manual_seed(tcfg.seed)
    model = BaselinePredictor(bcfg)
    out = Path(out_dir)

    def batches(epoch: int, rank: int, world: int) -> Iterator[Any]:
        order = epoch_indices(len(scenes), epoch, tcfg.seed, rank, world)
        for part in chunks(order, tcfg.batch_size):
            yield collate([scenes[i] for i in part], bcfg.past, bcfg.horizon,
                          max_agents=max_agents)

    def loss(m: nn.Module, batch: Any) -> dict:
        return {"total": _unwrap(m).loss(m(batch), batch)}

    steps = math.ceil(len(scenes) / tcfg.batch_size)
    fingerprint = hashlib.sha256(json.dumps(
        {"scenes": [s.scene_id for s in scenes], "predictor": asdict(bcfg),
         "max_agents": max_agents}, sort_keys=True).encode()).hexdigest()
    fit(model, loss, batches, steps, out / "first_stage_train", tcfg, progress=progress,
        resume=resume, count=lambda b: b.batch_size, data_fingerprint=fingerprint,
        allow_extend=allow_extend)
    model.eval().save(out / "first_stage")
    return model


def build_cache(first: FirstStage, scenes: Sequence[Scene], out_dir: str | Path,
                batch_size: int = 32, meta: dict | None = None, progress: bool = True) -> Path:
    """Run the frozen first stage once over ``scenes`` and write a proposal cache."""
    first.predictor.eval()
    targets = first.adapter.targets
    return cache_first_stage(lambda b: first.adapter(first.predictor, b), targets,
                             scene_batches(scenes, first.make_batch, batch_size), out_dir,
                             meta=meta, progress=progress)


def build_out_of_fold_cache(scenes: Sequence[Scene], train_first: Callable[[Sequence[Scene], Path],
                            FirstStage], out_dir: str | Path, folds: int = 2,
                            batch_size: int = 32, progress: bool = True) -> Path:
    """A training cache whose proposals are *out of fold*: the scenes are cut into ``folds``
    parts, a first stage is trained on all parts but one (``train_first(scenes, work_dir)``)
    and proposes on the part it did not see. A first stage that has fit its own training scenes
    proposes far better there than on new scenes; a head trained on such proposals learns to
    refine proposals it will never see at test time. Out-of-fold proposals look like test-time
    ones (cross-fitting)."""
    out = Path(out_dir)
    parts = [list(range(k, len(scenes), folds)) for k in range(folds)]

    def gen():  # type: ignore[no-untyped-def]
        for k, held in enumerate(parts):
            rest = [i for j, p in enumerate(parts) if j != k for i in p]
            first = train_first([scenes[i] for i in rest], out / f"fold{k}")
            first.predictor.eval()
            with torch.no_grad():
                for batch in scene_batches(scenes, first.make_batch, batch_size, held):
                    p, s = first.adapter(first.predictor, batch)
                    fut, fm = first.adapter.targets(batch)
                    yield p, s, fut, fm, list(batch.scene_ids)

    from trnet.cache import write_cache

    return write_cache(gen(), out / "cache", meta={"out_of_fold": folds})


# The paper's ablation: which attention modules a head uses (TRNetConfig overrides).
ABLATION_VARIANTS: dict[str, dict[str, bool]] = {
    "pia": {"use_tqsa": False, "use_pia": True},
    "tqsa": {"use_tqsa": True, "use_pia": False},
    "both": {"use_tqsa": True, "use_pia": True},
}


def head_config_for(cache: ProposalCache, **overrides: Any) -> TRNetConfig:
    i = cache.index
    return TRNetConfig(feature_dim=i["feature_dim"], num_modes=i["num_modes"],
                       horizon=i["horizon"], **overrides)


VAL_EVERY = 10  # train_head's default validation split: every 10th training scene


def carve_validation(indices: Sequence[int], every: int = VAL_EVERY) -> tuple[list[int], list[int]]:
    """``(fit, validation)``: every ``every``-th of ``indices`` (offset ``every - 1``, in the
    given order) is validation."""
    idx = list(indices)
    val = idx[every - 1::every]
    chosen = set(val)
    return [i for i in idx if i not in chosen], val


def train_head(cache: ProposalCache, out_dir: str | Path, hcfg: Any, tcfg: TrainConfig,
               indices: Sequence[int] | None = None, progress: bool = True,
               resume: bool = True, val_indices: Sequence[int] | None = None,
               stop_after_epochs: int | None = None, convention: str = "argoverse",
               k: int | None = None, allow_extend: bool = False) -> nn.Module:
    """Train a head (``hcfg``: a :class:`TRNetConfig`, or a SmartRefine config) on cached
    proposals (the first stage never runs) and keep its best epoch on validation; the head goes
    to ``out_dir/trnet``.

    Validation: ``val_indices``, or by default every 10th of ``indices``
    (:func:`carve_validation`), which are then not fitted; ``val_indices=[]`` keeps the last
    epoch. The fresh head (epoch 0: the identity with ``identity_init``) and every epoch are
    scored by validation minFDE at the headline ``k`` (default ``min(6, M)``) in ``convention``;
    the best is kept, so the head is never worse than the identity on validation.
    ``out_dir/trnet/selection.json`` records the kept epoch and the validation curve.
    A resume must be the same run (cache content, split, head and training config; see
    :func:`trnet.train.fit`); ``allow_extend`` lets it run more epochs on purpose.
    """
    from trnet.heads import build_head, load_head

    torch.manual_seed(tcfg.seed)
    head = build_head(hcfg)
    idx = list(range(len(cache))) if indices is None else list(indices)
    if val_indices is None:
        idx, val = carve_validation(idx)
    else:
        val = list(val_indices)
    k = k or min(6, cache.index["num_modes"])
    out = Path(out_dir)
    best_dir, curve_path = out / "trnet_train" / "best", out / "trnet_train" / "selection.json"

    def batches(epoch: int, rank: int, world: int) -> Iterator[CachedBatch]:
        order = [idx[i] for i in epoch_indices(len(idx), epoch, tcfg.seed, rank, world)]
        return cache.batches(tcfg.batch_size, order)

    def loss(m: nn.Module, b: CachedBatch) -> dict:
        return _unwrap(m).loss(m(b.proposals, b.scene), b.future, b.future_mask)

    def validate(m: nn.Module) -> dict:
        r = evaluate_cache(m, cache, val, convention=convention, ks=(k,), batch_size=64,
                           paired=False)
        return {"val_minFDE": r["refined"]["minFDE"], "val_MR": r["refined"]["MR"],
                "val_first_stage_minFDE": r["first_stage"]["minFDE"],
                "val_first_stage_MR": r["first_stage"]["MR"]}

    selection = json.loads(curve_path.read_text()) if resume and curve_path.is_file() else None
    if val and selection is None:  # epoch 0: the fresh head
        head.eval()
        selection = {"k": k, "convention": convention, "val_scenes": len(val),
                     "curve": [{"epoch": 0, **validate(head)}], "kept_epoch": 0}
        _save_head(head, best_dir, cache)
        atomic_write_text(curve_path, json.dumps(selection, indent=2) + "\n")

    def on_epoch_end(epoch: int, m: nn.Module) -> dict:
        if not val:
            return {}
        rec = {"epoch": epoch + 1, **validate(m)}
        curve = selection["curve"]
        best = min(curve, key=lambda r: r["val_minFDE"])
        curve.append(rec)
        if rec["val_minFDE"] < best["val_minFDE"]:
            _save_head(_unwrap(m), best_dir, cache)
            selection["kept_epoch"] = epoch + 1
        atomic_write_text(curve_path, json.dumps(selection, indent=2) + "\n")
        return {k_: v for k_, v in rec.items() if k_ != "epoch"}

    steps = math.ceil(len(idx) / tcfg.batch_size)
    fp = cache.fingerprint  # the same run only: the same cache, split and head config
    fingerprint = None if fp is None else hashlib.sha256(json.dumps(
        {"cache": fp, "fit": idx, "val": val, "head": hcfg.to_dict()},
        sort_keys=True).encode()).hexdigest()
    fit(head, loss, batches, steps, out / "trnet_train", tcfg, progress=progress, resume=resume,
        on_epoch_end=on_epoch_end, count=lambda b: b.proposals.batch_size,
        stop_after_epochs=stop_after_epochs, data_fingerprint=fingerprint,
        allow_extend=allow_extend)
    if val:
        head = load_head(best_dir)
    _save_head(head.eval(), out / "trnet", cache)
    if val:
        atomic_write_text(out / "trnet" / "selection.json", json.dumps(selection, indent=2) + "\n")
    return head


def _save_head(head: nn.Module, directory: Path, cache: ProposalCache) -> None:
    """``save_pretrained`` with the cache's provenance where the head records one (TRNet)."""
    if isinstance(head, TRNet):
        head.save_pretrained(directory, provenance=cache.provenance)
    else:
        head.save_pretrained(directory)  # type: ignore[operator]


def _unwrap(m: nn.Module) -> nn.Module:
    return m.module if isinstance(m, nn.parallel.DistributedDataParallel) else m


def _target_samples(traj: torch.Tensor, scores: torch.Tensor, future: torch.Tensor,
                    future_mask: torch.Tensor, target_mask: torch.Tensor):  # type: ignore
    use = target_mask & future_mask.any(-1)
    return traj[use], scores[use], future[use], future_mask[use]


def new_metrics(convention: str, ks: Sequence[int]) -> dict[int, ForecastMetrics]:
    return {k: ForecastMetrics(k=k, convention=convention) for k in ks}


def summarise(first: dict[int, ForecastMetrics], refined: dict[int, ForecastMetrics] | None,
              ks: Sequence[int], convention: str) -> dict:
    """The result dict of the evaluators; ``refined=None``: the first stage alone."""
    def side(ms: dict[int, ForecastMetrics]) -> dict:
        main = ms[ks[0]].compute()
        out = {k: main[k] for k in ("minADE", "minFDE", "MR", "brier_minFDE")}
        for k in ks[1:]:
            r = ms[k].compute()
            out[f"k={k}"] = {n: r[n] for n in ("minADE", "minFDE", "MR", "brier_minFDE")}
        return out

    n = first[ks[0]].compute()
    return {"num_samples": int(n["num_samples"]), "num_skipped": int(n.get("num_skipped", 0)),
            "k": ks[0], "convention": convention, "first_stage": side(first),
            "refined": side(refined) if refined is not None else None}


@torch.no_grad()
def cache_metrics(heads: dict[str, nn.Module | None], cache: ProposalCache,
                  indices: Sequence[int] | None = None, convention: str = "argoverse",
                  ks: Sequence[int] = (6, 1), batch_size: int = 64
                  ) -> dict[str, dict[int, ForecastMetrics]]:
    """Metrics of several heads on the same cached scenes, in one pass over the cache:
    ``{name: {k: ForecastMetrics}}`` on the target agents; a ``None`` head is the first stage.
    The per-sample values (``ForecastMetrics.samples()``) are paired across heads, which is
    what :func:`trnet.metrics.paired_bootstrap` needs."""
    out = {name: new_metrics(convention, ks) for name in heads}
    for h in heads.values():
        if h is not None:
            h.eval()
    for b in cache.batches(batch_size, indices):
        p = b.proposals
        for name, h in heads.items():
            r = p if h is None else h(p, b.scene)  # Proposals or Refined
            _update(out[name], r.trajectories, r.scores, b.future, b.future_mask, p.target_mask)
    return out


# the comparisons of the ablation tables: (A, B) reads "B vs A"
ABLATION_PAIRS = (("first", "pia"), ("first", "tqsa"), ("first", "both"), ("pia", "tqsa"),
                  ("tqsa", "both"))


def evaluate_cache(head: nn.Module | None, cache: ProposalCache,
                   indices: Sequence[int] | None = None, convention: str = "argoverse",
                   ks: Sequence[int] = (6, 1), batch_size: int = 64, paired: bool = True) -> dict:
    """First stage vs refined metrics on the target agents of cached scenes; with ``paired``
    (and a head), ``result["paired"]``: the paired bootstrap of refined against first stage."""
    if head is None:
        ms = cache_metrics({"first": None}, cache, indices, convention, ks, batch_size)
        return summarise(ms["first"], ms["first"], ks, convention)
    return evaluate_heads({"refined": head}, cache, indices, convention, ks, batch_size,
                          pairs=(), paired=paired)[0]["refined"]


def evaluate_heads(heads: dict[str, nn.Module], cache: ProposalCache,
                   indices: Sequence[int] | None = None, convention: str = "argoverse",
                   ks: Sequence[int] = (6, 1), batch_size: int = 64,
                   pairs: Sequence[tuple[str, str]] | None = None, paired: bool = True
                   ) -> tuple[dict[str, dict], dict]:
    """:func:`evaluate_cache` for several heads in one pass over the cache.

    Returns ``({name: result}, comparisons)``: each result as :func:`evaluate_cache` gives it
    (with ``"paired"``: that head against the first stage), and the paired bootstraps of
    ``pairs`` (default :data:`ABLATION_PAIRS`; names: the heads' and ``"first"``)."""
    pairs = ABLATION_PAIRS if pairs is None else tuple(pairs)
    ms = cache_metrics({"first": None, **heads}, cache, indices, convention, ks, batch_size)
    vs_first = [("first", name) for name in heads if ("first", name) not in pairs]
    both = paired_comparison(ms, (*pairs, *vs_first), k=ks[0]) if paired else {}
    results = {}
    for name in heads:
        results[name] = summarise(ms["first"], ms[name], ks, convention)
        results[name]["per_target"] = per_target_changes(ms["first"][ks[0]], ms[name][ks[0]])
        if f"{name} vs first" in both:
            results[name]["paired"] = both[f"{name} vs first"]
    return results, {f"{b} vs {a}": both[f"{b} vs {a}"] for a, b in pairs
                     if f"{b} vs {a}" in both}


def per_target_changes(first: ForecastMetrics, refined: ForecastMetrics) -> dict:
    """What an average hides: per target (paired samples), the share made worse in minFDE by
    more than 0.5 m and 1 m (and better by more than 1 m), and the misses the refinement
    creates (``new_misses``: a hit before, a miss after) against those it fixes."""
    a, b = first.samples(), refined.samples()
    if a["minFDE"].shape != b["minFDE"].shape:
        raise ValueError(f"per_target_changes: expected paired samples, got {a['minFDE'].numel()}"
                         f" and {b['minFDE'].numel()}")
    n = max(1, a["minFDE"].numel())
    d = b["minFDE"] - a["minFDE"]
    new = int(((a["MR"] == 0) & (b["MR"] == 1)).sum())
    fixed = int(((a["MR"] == 1) & (b["MR"] == 0)).sum())
    return {"worse_0.5m": float((d > 0.5).sum()) / n, "worse_1m": float((d > 1.0).sum()) / n,
            "better_1m": float((d < -1.0).sum()) / n, "new_misses": new, "fixed_misses": fixed,
            "samples": int(a["minFDE"].numel())}


def paired_comparison(ms: dict[str, dict[int, ForecastMetrics]],
                      pairs: Sequence[tuple[str, str]] = ABLATION_PAIRS, k: int = 6,
                      metrics: Sequence[str] = ("minFDE", "MR"), resamples: int = 10_000,
                      seed: int = 0) -> dict:
    """Paired bootstraps (:func:`trnet.metrics.paired_bootstrap`) between the heads of
    :func:`cache_metrics`: ``{"B vs A": {metric: {"change", "ci", "p_no_gain", ...}}}`` for each
    ``(A, B)`` in ``pairs`` whose two names are both present, with samples (negative change: B
    is better)."""
    from trnet.metrics import paired_bootstrap

    out = {}
    for a, b in pairs:
        if a in ms and b in ms and ms[a][k].num_samples:
            sa, sb = ms[a][k].samples(), ms[b][k].samples()
            out[f"{b} vs {a}"] = {m: paired_bootstrap(sa[m], sb[m], resamples, seed=seed)
                                  for m in metrics}
    return out


def format_paired(paired: dict) -> str:
    """One line per comparison and metric of :func:`paired_comparison`."""
    lines = []
    for pair, per_metric in paired.items():
        for m, r in per_metric.items():
            lo, hi = r["ci"]
            lines.append(f"{pair:16s} {m:8s} {r['change'] * 100:+7.2f}%   95% CI "
                         f"[{lo * 100:+.2f}%, {hi * 100:+.2f}%]   P(no gain) {r['p_no_gain']:.3f}")
    return "\n".join(lines)


def _update(ms: dict[int, ForecastMetrics], traj, scores, future, fmask, tmask) -> None:  # type: ignore
    t, s, f, m = _target_samples(traj, scores, future, fmask, tmask)
    for metric in ms.values():
        metric.update(t, s, f, m)


@torch.no_grad()
def evaluate_batches(predictor: nn.Module, adapter: Any, head: nn.Module | None,
                     batches: Iterable[Any], convention: str = "argoverse",
                     ks: Sequence[int] = (6, 1), progress: bool = True,
                     total: int | None = None,
                     on_batch: Callable[..., None] | None = None) -> dict:
    """Run ``adapter(predictor, batch)`` and ``head`` over ``batches`` and compare them: the
    result dict of :func:`format_table`, with the paired bootstrap of minFDE and MR at
    ``ks[0]`` under ``"paired"``. ``head=None`` evaluates the first stage alone.
    ``on_batch(batch, proposals, scene, refined)`` sees every batch's outputs (pictures)."""
    from trnet.progress import progress_bar

    fm, rm = new_metrics(convention, ks), new_metrics(convention, ks)
    predictor.eval()
    if head is not None:
        head.eval()
    for batch in progress_bar(batches, desc="evaluating", total=total, disable=not progress):
        p, scene = adapter(predictor, batch)
        fut, fmask = adapter.targets(batch)
        _update(fm, p.trajectories, p.scores, fut, fmask, p.target_mask)
        r = None
        if head is not None:
            r = head(p, scene)
            _update(rm, r.trajectories, r.scores, fut, fmask, p.target_mask)
        if on_batch is not None:
            on_batch(batch, p, scene, r)
    if head is None:
        return summarise(fm, None, ks, convention)
    result = summarise(fm, rm, ks, convention)
    paired = paired_comparison({"first": fm, "refined": rm}, [("first", "refined")], k=ks[0])
    if paired:
        result["paired"] = paired["refined vs first"]
    return result


def evaluate_two_stage(first: FirstStage, head: TRNet | None, scenes: Sequence[Scene],
                       convention: str = "argoverse", ks: Sequence[int] = (6, 1),
                       batch_size: int = 32, progress: bool = True,
                       on_batch: Callable[..., None] | None = None) -> dict:
    """Run both stages on ``scenes`` (no cache) and compare them; ``head=None`` evaluates the
    first stage alone (``"refined": None``); ``on_batch`` as in :func:`evaluate_batches`."""
    return evaluate_batches(first.predictor, first.adapter, head,
                            scene_batches(scenes, first.make_batch, batch_size), convention, ks,
                            progress, total=math.ceil(len(scenes) / batch_size),
                            on_batch=on_batch)


def format_table(result: dict) -> str:
    """A before/after table of a result dict from the evaluators."""
    ks = [result["k"]] + [int(k[2:]) for k in result["first_stage"] if k.startswith("k=")]
    lines = [f"{result['num_samples']} samples, {result['convention']} convention"]
    if result.get("refined") is None:  # the first stage alone
        lines.append(f"{'metric':<16}{'first stage':>12}")
        for k in ks:
            f = result["first_stage"] if k == result["k"] else result["first_stage"][f"k={k}"]
            lines += [f"{name + str(k):<16}{f[name]:>12.4f}"
                      for name in ("minADE", "minFDE", "MR", "brier_minFDE")]
        return "\n".join(lines)
    lines.append(f"{'metric':<16}{'first stage':>12}{'refined':>12}{'change':>10}")
    for k in ks:
        f = result["first_stage"] if k == result["k"] else result["first_stage"][f"k={k}"]
        r = result["refined"] if k == result["k"] else result["refined"][f"k={k}"]
        for name in ("minADE", "minFDE", "MR", "brier_minFDE"):
            a, b = f[name], r[name]
            ch = f"{(b - a) / a * 100:+.1f}%" if a else "n/a"
            lines.append(f"{name + str(k):<16}{a:>12.4f}{b:>12.4f}{ch:>10}")
    for name, r in result.get("paired", {}).items():
        lo, hi = r["ci"]
        lines.append(f"{name + str(result['k'])} change {r['change'] * 100:+.2f}%: paired "
                     f"bootstrap 95% CI [{lo * 100:+.2f}%, {hi * 100:+.2f}%], P(no gain) "
                     f"{r['p_no_gain']:.3f}")
    return "\n".join(lines)
