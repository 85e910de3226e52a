"""Frozen-proposal caches: run a first stage once, fine-tune heads many times.

Layout of a cache folder::

    index.json              sizes, scene ids, the first stage that made it (``meta``), its
                            provenance, and each shard with its size and sha256
    shard-00000.safetensors ragged per-scene tensors, concatenated:
        trajectories [sum N, M, F, 2]   scores [sum N, M]   features [sum N, M, D]
        origins [sum N, 2]   headings [sum N]   target [sum N] (uint8)
        future [sum N, F, 2]   future_mask [sum N, F] (uint8)
        points [sum L, 2]   point_types [sum L]
        agent_offsets [S+1]   point_offsets [S+1]   (int64, per scene of the shard)

Everything is in the batch frame of :mod:`trnet.data.batch` (each scene translated by its first
target's current position). Reading uses ``safe_open``: tensors are memory-mapped and only the
slices of the requested scenes are materialised.

Whole or not at all: a build writes into a fresh temporary folder and swaps it into place when
complete (:func:`trnet.atomic.building_dir`), so a build killed at any point leaves the old
cache (or none). Opening a cache checks every shard's size; the first read of a shard checks its
sha256 (:mod:`trnet.shards`); a partial or mixed folder is refused with a
:class:`~trnet.errors.DataError` naming it. Caches of the first format
(``trnet-proposal-cache-v1``, no sizes or hashes) are refused, naming the format found and the
one expected: rebuild them with ``trnet cache``.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from torch import Tensor

from trnet.data.device import is_cuda, to_device
from trnet.errors import DataError
from trnet.io import shards as sh
from trnet.io.atomic import atomic_write_text, building_dir
from trnet.io.checkpoint import save_tensors
from trnet.io.provenance import cache_provenance
from trnet.types import Proposals, SceneContext

INDEX = "index.json"
FORMAT = "trnet-proposal-cache-v2"
# Formats no longer read, with what they were (the error that refuses one says it).
RETIRED_FORMATS = {"trnet-proposal-cache-v1": "the first cache format, which records no shard "
                                              "sizes or hashes"}


@dataclass(frozen=True)
class CachedBatch:
    """One training batch read from a cache."""

    proposals: Proposals
    scene: SceneContext
    future: Tensor  # [B,N,F,2]
    future_mask: Tensor  # [B,N,F]
    scene_ids: list[str]

    def to(self, device: str | torch.device, pin_memory: bool = False) -> CachedBatch:
        """Every tensor on ``device`` (``non_blocking=True``; ``pin_memory``: through pinned host
        memory when ``device`` is CUDA)."""
        return to_device(self, device, pin=pin_memory)


def write_cache(batches: Iterable[tuple[Proposals, SceneContext, Tensor, Tensor, list[str]]],
                directory: str | Path, meta: dict[str, Any] | None = None,
                scenes_per_shard: int = 512, provenance: dict[str, Any] | None = None) -> Path:
    """Write ``(proposals, scene, future, future_mask, scene_ids)`` batches to ``directory``,
    replacing a cache already there only once the new one is complete.

    ``provenance`` defaults to :func:`trnet.provenance.cache_provenance` of ``meta``.
    """
    directory = Path(directory)
    with building_dir(directory, sh.is_own_entry) as tmp:
        _write_cache_into(batches, tmp, meta or {}, scenes_per_shard,
                          provenance if provenance is not None else cache_provenance(meta))
    return directory


def _write_cache_into(batches: Iterable[tuple[Proposals, SceneContext, Tensor, Tensor,
                                              list[str]]],
                      directory: Path, meta: dict[str, Any], scenes_per_shard: int,
                      provenance: dict[str, Any]) -> None:
    shards: list[dict] = []
    ids: list[str] = []
    buf: dict[str, list[Tensor]] = {}
    counts: list[tuple[int, int]] = []
    sizes: dict[str, int] = {}

    def flush() -> None:
        if not counts:
            return
        agents = torch.tensor([0] + [c[0] for c in counts], device="cpu").cumsum(0)
        points = torch.tensor([0] + [c[1] for c in counts], device="cpu").cumsum(0)
        tensors = {k: torch.cat(v) for k, v in buf.items()}
        tensors["agent_offsets"], tensors["point_offsets"] = agents, points
        path = save_tensors(directory / sh.shard_name(len(shards)), tensors,
                            metadata={"format": FORMAT})
        shards.append({**sh.describe(path), "scenes": len(counts)})
        buf.clear()
        counts.clear()

    for proposals, scene, future, future_mask, scene_ids in batches:
        p = proposals.detach().to("cpu")
        sizes = {"num_modes": p.num_modes, "horizon": p.horizon, "feature_dim": p.feature_dim}
        for b in range(p.batch_size):
            am = p.agent_mask[b]
            pm = scene.point_mask[b].cpu()
            parts = {
                "trajectories": p.trajectories[b, am], "scores": p.scores[b, am],
                "features": p.features[b, am], "origins": p.origins[b, am],
                "headings": p.headings[b, am], "target": p.target_mask[b, am].to(torch.uint8),
                "future": future[b].cpu()[am], "future_mask": future_mask[b].cpu()[am].to(
                    torch.uint8),
                "points": scene.points[b].cpu()[pm], "point_types": scene.point_types[b].cpu()[pm],
            }
            for k, v in parts.items():
                buf.setdefault(k, []).append(v.contiguous())
            counts.append((int(am.sum()), int(pm.sum())))
            ids.append(scene_ids[b])
            if len(counts) >= scenes_per_shard:
                flush()
    flush()
    index = {"format": FORMAT, **sizes, "num_scenes": len(ids), "shards": shards,
             "scene_ids": ids, "meta": meta, "provenance": provenance}
    atomic_write_text(directory / INDEX, json.dumps(index, indent=1) + "\n")


class ProposalCache:
    """Lazy, memory-mapped reader of a cache folder. ``len(cache)`` scenes; ``cache[i]`` gives
    one scene's tensors; :meth:`batches` yields :class:`CachedBatch` objects."""

    def __init__(self, directory: str | Path) -> None:
        self.directory = Path(directory)
        path = self.directory / INDEX
        if not path.is_file():
            raise FileNotFoundError(f"{path}: not a trnet proposal cache (no {INDEX}); write one "
                                    "with `trnet cache`")
        self.index = index = sh.read_index(path, "a trnet proposal cache")
        fmt = index.get("format")
        if fmt != FORMAT:
            why = (f" ({RETIRED_FORMATS[fmt]}; its reader is retired: rebuild the cache with "
                   f"`trnet cache`)" if fmt in RETIRED_FORMATS else "")
            raise DataError(f"{path}: format: expected {FORMAT!r}, got {fmt!r}{why}", path=path,
                            reason="retired_format" if why else None)
        shard_list = sh.need(index, "shards", list, path)
        ids = sh.need(index, "scene_ids", list, path)
        for key in ("num_modes", "horizon", "feature_dim"):
            if shard_list:
                sh.need(index, key, int, path)
        self._handles: dict[int, Any] = {}
        self._offsets: dict[int, tuple[Tensor, Tensor]] = {}
        self._where: list[tuple[int, int]] = []
        for s, shard in enumerate(shard_list):
            sh.check_entry(self.directory, shard, path, hash=False)
            n = shard.get("scenes") if isinstance(shard, dict) else None
            if not isinstance(n, int) or n < 0:
                raise DataError(f"{path}: shards[{s}]['scenes']: expected a count >= 0, got "
                                f"{n!r}", path=path)
            self._where += [(s, i) for i in range(n)]
        if len(ids) != len(self._where) or index.get("num_scenes", len(ids)) != len(ids):
            raise DataError(f"{path}: expected as many scene ids ({len(ids)}) as scenes in the "
                            f"shards ({len(self._where)}) and num_scenes "
                            f"({index.get('num_scenes')})", path=path)

    @property
    def meta(self) -> dict[str, Any]:
        return self.index.get("meta", {})

    @property
    def provenance(self) -> dict[str, Any]:
        """What made this cache (:func:`trnet.provenance.cache_provenance`)."""
        return dict(self.index.get("provenance") or {})

    @property
    def fingerprint(self) -> str:
        """A sha256 over the shards' hashes and the scene ids: equal for two caches with the same
        content, different otherwise (pass it to :func:`trnet.train.fit` as
        ``data_fingerprint``)."""
        doc = {"shards": [s["sha256"] for s in self.index["shards"]],
               "scene_ids": self.index["scene_ids"]}
        return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()

    @property
    def scene_ids(self) -> list[str]:
        return list(self.index["scene_ids"])

    def __len__(self) -> int:
        return len(self._where)

    def _shard(self, s: int):  # type: ignore[no-untyped-def]
        if s not in self._handles:
            entry = self.index["shards"][s]
            path = self.directory / entry["file"]
            sh.check_entry(self.directory, entry, self.directory / INDEX, hash=True)
            try:
                f = safe_open(str(path), framework="pt")
                offsets = (f.get_tensor("agent_offsets"), f.get_tensor("point_offsets"))
            except (SafetensorError, OSError) as e:
                raise DataError(f"{path}: expected a cache shard, got an unreadable file ({e})",
                                path=path, reason="unreadable") from None
            self._handles[s] = f
            self._offsets[s] = offsets
        return self._handles[s]

    def __getitem__(self, i: int) -> dict[str, Tensor]:
        s, j = self._where[i]
        f = self._shard(s)
        ao, po = self._offsets[s]
        a0, a1, p0, p1 = int(ao[j]), int(ao[j + 1]), int(po[j]), int(po[j + 1])
        out = {}
        # safetensors' get_slice makes its tensors with torch.asarray and no device, so on
        # PyTorch's default device (torch.set_default_device("cuda") would put every slice on
        # the GPU, one copy per field); the shard is on the CPU, and so are its slices
        with torch.device("cpu"):
            for k in ("trajectories", "scores", "features", "origins", "headings", "target",
                      "future", "future_mask"):
                out[k] = f.get_slice(k)[a0:a1]
            out["points"] = f.get_slice("points")[p0:p1]
            out["point_types"] = f.get_slice("point_types")[p0:p1]
        return out

    def collate(self, items: Sequence[dict[str, Tensor]], ids: list[str]) -> CachedBatch:
        p = Proposals.from_list([x["trajectories"] for x in items], [x["scores"] for x in items],
                                [x["features"] for x in items], [x["origins"] for x in items],
                                [x["headings"] for x in items],
                                target_mask=[x["target"].bool() for x in items])
        scene = SceneContext.from_list([x["points"] for x in items],
                                       [x["point_types"] for x in items])
        n = p.num_agents
        fut = p.trajectories.new_zeros(len(items), n, p.horizon, 2)
        fm = torch.zeros(len(items), n, p.horizon, dtype=torch.bool, device=fut.device)
        for b, x in enumerate(items):
            fut[b, : x["future"].shape[0]] = x["future"]
            fm[b, : x["future"].shape[0]] = x["future_mask"].bool()
        return CachedBatch(p, scene, fut, fm, ids)

    def batches(self, batch_size: int, indices: Sequence[int] | None = None,
                shuffle: bool = False, generator: torch.Generator | None = None,
                device: str | torch.device | None = None) -> Iterator[CachedBatch]:
        """Batches of ``batch_size`` scenes of ``indices`` (default all, in order). ``device``
        (default: where the cache is read, the CPU): each batch is moved there with
        ``non_blocking=True``, through pinned memory when it is a CUDA device."""
        pin = is_cuda(device)
        idx = list(range(len(self))) if indices is None else list(indices)
        if shuffle:
            device = generator.device if generator is not None else "cpu"
            perm = torch.randperm(len(idx), generator=generator, device=device).tolist()
            idx = [idx[i] for i in perm]
        ids = self.index["scene_ids"]
        for k in range(0, len(idx), batch_size):
            chunk = idx[k:k + batch_size]
            batch = self.collate([self[i] for i in chunk], [ids[i] for i in chunk])
            yield batch if device is None else batch.to(device, pin_memory=pin)


def cache_first_stage(propose: Callable[[Any], tuple[Proposals, SceneContext]],
                      targets: Callable[[Any], tuple[Tensor, Tensor]],
                      batches: Iterable[Any], directory: str | Path,
                      meta: dict[str, Any] | None = None, progress: bool = True) -> Path:
    """Run ``propose(batch)`` (a frozen first stage behind its adapter) over ``batches`` once and
    write the cache."""
    from trnet.progress import progress_bar

    def gen():  # type: ignore[no-untyped-def]
        with torch.no_grad():
            for batch in progress_bar(batches, desc="caching", disable=not progress):
                p, s = propose(batch)
                fut, fm = targets(batch)
                yield p, s, fut, fm, list(batch.scene_ids)

    return write_cache(gen(), directory, meta=meta)
