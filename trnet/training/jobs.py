"""The pipeline's training jobs: train the built-in first stage, cache a first stage's
proposals, train a head on a cache (keeping its best epoch on validation).

The CLI (:mod:`trnet.cli`), the demo and the examples are thin layers over these and
:mod:`trnet.evaluation`.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch
from torch import nn

from trnet.adapter import FirstStage
from trnet.adapters.baseline import BaselineConfig, BaselinePredictor
from trnet.config import TRNetConfig
from trnet.data.batch import chunks, collate, scene_batches
from trnet.data.device import is_cuda, to_device
from trnet.data.scene import Scene
from trnet.evaluation.evaluators import evaluate_cache
from trnet.heads import build_head, load_head
from trnet.io.atomic import atomic_write_text
from trnet.io.cache import CachedBatch, ProposalCache, cache_first_stage, write_cache
from trnet.training.loop import TrainConfig, epoch_indices, fit


def train_baseline(scenes: Sequence[Scene], out_dir: str | Path, bcfg: BaselineConfig,
                   tcfg: TrainConfig, max_agents: int = 64, progress: bool = True,
                   resume: bool = True, allow_extend: bool = False,
                   device: str | torch.device | None = None) -> BaselinePredictor:
    """Train the built-in predictor on ``scenes``; its weights go to ``out_dir/first_stage``.
    A resume must be the same run (scene ids, predictor and training config). ``device``: where
    it trains (the batches are moved there with ``non_blocking=True``)."""
    torch.manual_seed(tcfg.seed)
    model = BaselinePredictor(bcfg)
    if device is not None:
        model.to(device)
    out = Path(out_dir)

    def batches(epoch: int, rank: int, world: int) -> Iterator[Any]:
        order = epoch_indices(len(scenes), epoch, tcfg.seed, rank, world)
        for part in chunks(order, tcfg.batch_size):
            yield to_device(collate([scenes[i] for i in part], bcfg.past, bcfg.horizon,
                                    max_agents=max_agents), device, pin=is_cuda(device))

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
                batch_size: int = 32, meta: dict | None = None, progress: bool = True,
                device: str | torch.device | None = None) -> Path:
    """Run the frozen first stage once over ``scenes`` and write a proposal cache. ``device``:
    where the first stage runs (the cache is written from the CPU either way)."""
    if device is not None:
        first.predictor.to(device)
    first.predictor.eval()
    targets = first.adapter.targets
    batches = (to_device(b, device, pin=is_cuda(device))
               for b in scene_batches(scenes, first.make_batch, batch_size))
    return cache_first_stage(lambda b: first.adapter(first.predictor, b), targets, batches,
                             out_dir, meta=meta, progress=progress)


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
               k: int | None = None, allow_extend: bool = False,
               device: str | torch.device | None = None) -> nn.Module:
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
    ``device``: where the head trains and is validated (batches moved with ``non_blocking=True``
    through pinned memory on CUDA); the returned head is the saved one, on the CPU.
    """

    torch.manual_seed(tcfg.seed)
    head = build_head(hcfg)
    if device is not None:
        head.to(device)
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
        return cache.batches(tcfg.batch_size, order, device=device)

    def loss(m: nn.Module, b: CachedBatch) -> dict:
        return _unwrap(m).loss(m(b.proposals, b.scene), b.future, b.future_mask)

    def validate(m: nn.Module) -> dict:
        r = evaluate_cache(m, cache, val, convention=convention, ks=(k,), batch_size=64,
                           paired=False, device=device)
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
    elif device is not None:
        head.to("cpu")
    _save_head(head.eval(), out / "trnet", cache)
    if val:
        atomic_write_text(out / "trnet" / "selection.json", json.dumps(selection, indent=2) + "\n")
    return head


def _save_head(head: nn.Module, directory: Path, cache: ProposalCache) -> None:
    """``save_pretrained`` with the cache's provenance (every head type records it)."""
    head.save_pretrained(directory, provenance=cache.provenance)  # type: ignore[operator]


def _unwrap(m: nn.Module) -> nn.Module:
    return m.module if isinstance(m, nn.parallel.DistributedDataParallel) else m
