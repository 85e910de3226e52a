"""trnet's safetensors files: sorted metadata (identical tensors give identical bytes) and a
content hash of the tensors, checked on every load.

The ``safetensors`` library writes its string metadata in a random order per process, so two
saves of the same weights differ in their bytes. :func:`dump` re-emits the header with the
metadata keys sorted and adds ``content_sha256``: the sha256 of the tensor table (names, dtypes,
shapes, offsets; canonical JSON) followed by the data section. :func:`parse` recomputes it, so a
flipped byte anywhere in the tensors is caught, naming the file. A file without
``content_sha256`` (written before trnet recorded it) loads unchecked: :func:`parse` reports
``checked=False``.

File layout (the safetensors format): 8 bytes little-endian header length ``n``, ``n`` bytes of
JSON header (``__metadata__`` and one entry per tensor), then the data section.
"""

from __future__ import annotations

import hashlib
import json
import os
import struct
from dataclasses import dataclass
from pathlib import Path

from trnet.errors import CheckpointError

HASH_KEY = "content_sha256"
MAX_HEADER = 100 * 1024 * 1024  # bytes; the safetensors library's own bound


@dataclass(frozen=True)
class Parsed:
    """One file split into its parts: ``metadata`` (str -> str), ``checked`` (whether it had a
    content hash, which then matched)."""

    metadata: dict[str, str]
    checked: bool


def _split(raw: bytes, source: str) -> tuple[dict, bytes]:
    if len(raw) < 8:
        raise CheckpointError(f"{source}: expected a safetensors file, got {len(raw)} bytes "
                              f"(truncated or empty?)", path=source, reason="truncated")
    (n,) = struct.unpack("<Q", raw[:8])
    if n > min(MAX_HEADER, len(raw) - 8):
        raise CheckpointError(f"{source}: expected a safetensors header of at most "
                              f"{len(raw) - 8} bytes, got a length field of {n} (truncated or "
                              f"corrupt)", path=source, reason="truncated")
    try:
        header = json.loads(raw[8:8 + n].decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{source}: expected a JSON safetensors header, got unreadable "
                              f"bytes ({e})", path=source, reason="corrupt") from None
    if not isinstance(header, dict):
        raise CheckpointError(f"{source}: expected a JSON object as the safetensors header, got "
                              f"{type(header).__name__}", path=source, reason="corrupt")
    return header, raw[8 + n:]


def _content_hash(header: dict, data: bytes) -> str:
    table = {k: v for k, v in header.items() if k != "__metadata__"}
    h = hashlib.sha256(json.dumps(table, sort_keys=True, separators=(",", ":")).encode())
    h.update(data)
    return h.hexdigest()


def dump(raw: bytes, metadata: dict[str, str] | None = None) -> bytes:
    """Re-emit ``raw`` (``safetensors.torch.save(...)`` or ``safetensors.numpy.save(...)``
    bytes) with ``metadata`` plus ``content_sha256``, keys sorted. Returns the file bytes."""
    header, data = _split(raw, "<new safetensors bytes>")
    header.pop("__metadata__", None)
    meta = {str(k): str(v) for k, v in (metadata or {}).items()}
    meta[HASH_KEY] = _content_hash(header, data)
    out = {"__metadata__": dict(sorted(meta.items())), **header}
    text = json.dumps(out, separators=(",", ":"), ensure_ascii=False).encode("utf-8")
    text += b" " * (-len(text) % 8)
    return struct.pack("<Q", len(text)) + text + data


def parse(raw: bytes, source: str) -> Parsed:
    """Check ``raw`` (a file's bytes; ``source`` names it in errors) and return its metadata.

    Raises :class:`~trnet.errors.CheckpointError` when the header is unreadable or the content
    hash is present and does not match.
    """
    header, data = _split(raw, source)
    meta = header.get("__metadata__") or {}
    if not isinstance(meta, dict):
        raise CheckpointError(f"{source}: expected a string map as __metadata__, got "
                              f"{type(meta).__name__}", path=source, reason="corrupt")
    want = meta.get(HASH_KEY)
    if want is None:
        return Parsed(dict(meta), checked=False)
    got = _content_hash(header, data)
    if got != want:
        raise CheckpointError(f"{source}: content hash mismatch: expected {want} (recorded when "
                              f"written), got {got}: the tensors changed on disk (a flipped or "
                              f"truncated byte?)", path=source, reason="hash_mismatch")
    return Parsed(dict(meta), checked=True)


def read_bytes(path: str | os.PathLike) -> bytes:
    """A file's bytes, with a missing file or a read error named."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: weights file not found")
    try:
        return path.read_bytes()
    except OSError as e:
        raise CheckpointError(f"{path}: cannot be read ({e})", path=path,
                              reason="unreadable") from None
