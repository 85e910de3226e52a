"""Where proposals and heads come from: fingerprints of weights and caches, and the check that a
head is evaluated on proposals of the first stage it was trained on.

* :func:`weights_fingerprint`: the sha256 of a weights folder's files (relative names and
  contents), or of one file.
* :func:`cache_provenance`: what a proposal cache records in its index: the trnet version, the
  data spec and split, the adapter, and the first-stage weights' fingerprint where the cache's
  ``meta["weights"]`` names a folder that exists.
* :func:`head_cache_mismatches` / :func:`warn_if_other_first_stage`: compare the provenance a
  head was saved with (``save_pretrained(dir, provenance=cache.provenance)``) against a cache.
  A head trained on one first stage's proposals and evaluated on another's gives numbers that
  mean little; this warns.
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from pathlib import Path
from typing import Any

from trnet._version import __version__
from trnet.io.atomic import sha256_file
from trnet.io.checkpoint import PROVENANCE_KEY, WEIGHTS_NAME, read_metadata

# The provenance fields that must agree between a head and the cache it is evaluated on.
COMPARED = ("first_stage_weights_sha256", "adapter")


class ProvenanceWarning(UserWarning):
    """A head is used with proposals from another first stage than it was trained on."""


def weights_fingerprint(path: str | os.PathLike) -> str | None:
    """The sha256 of a weights file, or of a folder's files (sorted relative names and their
    sha256s); ``None`` when ``path`` does not exist."""
    p = Path(path)
    if p.is_file():
        return sha256_file(p)
    if not p.is_dir():
        return None
    h = hashlib.sha256()
    for f in sorted(q for q in p.rglob("*") if q.is_file()):
        h.update(f"{f.relative_to(p).as_posix()}\0{sha256_file(f)}\n".encode())
    return h.hexdigest()


def cache_provenance(meta: dict[str, Any] | None = None) -> dict[str, Any]:
    """Provenance for a cache built with ``meta`` (``trnet cache`` passes ``adapter``,
    ``weights``, ``data``, ``map``, ``split``). The first-stage fingerprint is that of
    ``weights/first_stage`` (or ``weights`` itself), ``None`` where unknown."""
    meta = meta or {}
    weights = meta.get("weights")
    fp = None
    if isinstance(weights, str) and weights not in ("", "None"):
        w = Path(weights)
        fp = weights_fingerprint(w / "first_stage" if (w / "first_stage").is_dir() else w)
    return {"trnet_version": __version__, "adapter": meta.get("adapter"),
            "first_stage_weights_sha256": fp, "data": meta.get("data"), "map": meta.get("map"),
            "split": meta.get("split")}


def head_cache_mismatches(head_provenance: dict[str, Any] | None,
                          cache_provenance: dict[str, Any] | None) -> list[str]:
    """The :data:`COMPARED` fields known on both sides that differ, as readable lines."""
    if not head_provenance or not cache_provenance:
        return []
    out = []
    for key in COMPARED:
        a, b = head_provenance.get(key), cache_provenance.get(key)
        if a is not None and b is not None and a != b:
            out.append(f"{key}: {a!r} for the head's training proposals, {b!r} for this cache")
    return out


def warn_if_other_first_stage(head_dir: str | os.PathLike, cache: Any) -> list[str]:
    """Warn (:class:`ProvenanceWarning`) when the head in ``head_dir`` was trained on proposals
    of another first stage than ``cache`` (a :class:`~trnet.cache.ProposalCache`) holds.
    Returns the differences (empty: same first stage, or unknown on either side)."""
    meta = read_metadata(Path(head_dir) / WEIGHTS_NAME)
    recorded = json.loads(meta[PROVENANCE_KEY]) if PROVENANCE_KEY in meta else None
    diff = head_cache_mismatches(recorded, getattr(cache, "provenance", None))
    if diff:
        warnings.warn(f"{head_dir}: this head was trained on another first stage's proposals "
                      f"than {getattr(cache, 'directory', 'the cache')} holds ("
                      + "; ".join(diff) + "); its refinement may not transfer",
                      ProvenanceWarning, stacklevel=2)
    return diff
