"""The index of a sharded folder (a proposal cache, a scene store): reading it, describing each
shard by its size and content hash, and checking a shard against its entry.

A folder is built whole in a temporary sibling and swapped into place (:mod:`trnet.atomic`), so
a complete index always sits beside its own shards. The checks here catch what that cannot: a
shard replaced, truncated or damaged afterwards, or a folder assembled by hand from two builds.
Each refusal names the folder, the shard, the expected and the actual value.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any

from trnet.errors import DataError
from trnet.io.atomic import sha256_file

SHARD_RE = re.compile(r"shard-\d{5}\.safetensors")


def shard_name(k: int) -> str:
    return f"shard-{k:05d}.safetensors"


def is_own_entry(name: str, index: str = "index.json") -> bool:
    """Whether ``name`` is one a sharded folder writes (its index or a shard)."""
    return name == index or SHARD_RE.fullmatch(name) is not None


def describe(path: Path) -> dict[str, Any]:
    """``{"file", "bytes", "sha256"}`` of a written shard."""
    return {"file": path.name, "bytes": path.stat().st_size, "sha256": sha256_file(path)}


def read_index(path: Path, what: str) -> dict[str, Any]:
    """``path`` as a JSON object, every failure a :class:`DataError` naming the file."""
    try:
        text = path.read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise
    except UnicodeDecodeError as e:
        raise DataError(f"{path}: expected the UTF-8 JSON index of {what}, got undecodable "
                        f"bytes at offset {e.start}", path=path) from None
    except OSError as e:
        raise DataError(f"{path}: cannot read the index of {what}: {e}", path=path,
                        reason="unreadable") from None
    try:
        index = json.loads(text)
    except json.JSONDecodeError as e:
        raise DataError(f"{path}: expected the JSON index of {what}, got invalid JSON ({e}); a "
                        f"partial or damaged folder?", path=path) from None
    if not isinstance(index, dict):
        raise DataError(f"{path}: expected a JSON object as the index of {what}, got "
                        f"{type(index).__name__}", path=path)
    return index


def need(index: dict[str, Any], key: str, kind: type | tuple[type, ...], path: Path) -> Any:
    """``index[key]``, which must be a ``kind``; else a :class:`DataError` naming the key."""
    if key not in index:
        raise DataError(f"{path}: expected the key {key!r} in the index, got keys "
                        f"{sorted(index)[:10]}", path=path)
    v = index[key]
    if not isinstance(v, kind) or isinstance(v, bool) and kind is not bool:
        raise DataError(f"{path}: index[{key!r}]: expected {getattr(kind, '__name__', kind)}, "
                        f"got {type(v).__name__}", path=path)
    return v


def check_entry(directory: Path, entry: Any, index_path: Path, hash: bool = True) -> Path:
    """Check one shard against its index entry: present, the recorded size, and (with ``hash``)
    the recorded sha256. Returns the shard's path."""
    if not (isinstance(entry, dict) and isinstance(entry.get("file"), str)
            and SHARD_RE.fullmatch(entry["file"])):
        raise DataError(f"{index_path}: expected shard entries {{'file': 'shard-NNNNN."
                        f"safetensors', 'bytes', 'sha256'}}, got {entry!r:.120}", path=index_path)
    path = directory / entry["file"]
    hint = ("a partial or mixed folder (a build killed part-way, or files from two builds); "
            "rebuild it")
    try:
        size = os.stat(path).st_size
    except OSError as e:
        raise DataError(f"{directory}: {hint}: the index lists {entry['file']}, which cannot be "
                        f"read ({e.strerror})", path=directory, reason="partial_folder") from None
    if size != entry.get("bytes"):
        raise DataError(f"{directory}: {hint}: {entry['file']} has {size} bytes, the index "
                        f"records {entry.get('bytes')}", path=directory, reason="partial_folder")
    if hash:
        got = sha256_file(path)
        if got != entry.get("sha256"):
            raise DataError(f"{directory}: {hint}: {entry['file']} has sha256 {got}, the index "
                            f"records {entry.get('sha256')}", path=directory,
                            reason="partial_folder")
    return path
