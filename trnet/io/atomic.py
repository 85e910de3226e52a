"""Writes that are whole or not at all: one file (:func:`atomic_write`), or one folder
(:func:`building_dir`), and the content hash every index records (:func:`sha256_file`).

* A file is written to a temporary name in its folder, flushed to disk (``fsync``), renamed onto
  its path, and the folder's entry is flushed too: after a crash the path holds the old bytes or
  the new bytes.
* A folder (a proposal cache, a scene store) is built in a fresh temporary sibling
  ``.NAME.tmp-PID-XXXX`` and swapped into place when complete. On Linux the swap is one
  ``renameat2(RENAME_EXCHANGE)``, so the path always holds the old folder or the new one; where
  that call is missing the old folder is first renamed aside, leaving a moment in which the path
  does not exist (a reader then refuses it: never a mix). Leftovers of killed builds are removed by
  the next build once their process is gone.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path


def fsync_dir(directory: str | os.PathLike) -> None:
    """Flush a folder's entries (renames, new files) to disk; a no-op where unsupported."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _fsync_file(path: str | os.PathLike) -> None:
    with open(path, "rb+") as fh:
        os.fsync(fh.fileno())


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write(path: str | os.PathLike, write: Callable[[str], None]) -> Path:
    """Call ``write(tmp_path)``, flush it to disk and rename it onto ``path``; nothing
    half-written is ever visible at ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        _fsync_file(tmp)
        os.chmod(tmp, 0o644 & ~_umask())  # mkstemp makes 0600 files
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    fsync_dir(path.parent)
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    return atomic_write(path, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    return atomic_write(path, lambda tmp: Path(tmp).write_bytes(data))


def sha256_file(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    """The hex sha256 of a file's bytes, read in ``chunk``-byte pieces."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()


# --- folders ---------------------------------------------------------------------------------
_AT_FDCWD = -100
_RENAME_EXCHANGE = 2


def _exchange(a: Path, b: Path) -> bool:
    """Swap two existing paths atomically (Linux ``renameat2``); False where unsupported."""
    try:
        fn = ctypes.CDLL(None, use_errno=True).renameat2
    except (AttributeError, OSError):
        return False
    rc = fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE)
    if rc == 0:
        return True
    err = ctypes.get_errno()
    if err in (22, 38, 95):  # EINVAL, ENOSYS, EOPNOTSUPP: this filesystem cannot exchange
        return False
    raise OSError(err, f"renameat2({a}, {b}, RENAME_EXCHANGE): {os.strerror(err)}")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _sweep(target: Path) -> None:
    """Remove ``.NAME.tmp-PID-*`` / ``.NAME.old-PID-*`` siblings whose process is gone."""
    for kind in ("tmp", "old"):
        for p in target.parent.glob(f".{target.name}.{kind}-*"):
            try:
                pid = int(p.name.rsplit(f".{kind}-", 1)[1].split("-", 1)[0])
            except (IndexError, ValueError):
                continue
            if pid == os.getpid() or not _alive(pid):
                shutil.rmtree(p, ignore_errors=True)


def _fsync_tree(root: Path) -> None:
    for p in root.rglob("*"):
        if p.is_file():
            _fsync_file(p)
    fsync_dir(root)


def replace_dir(new: Path, target: Path) -> None:
    """Put the complete folder ``new`` at ``target`` (replacing what is there), then remove the
    old folder."""
    if target.exists():
        if _exchange(new, target):
            fsync_dir(target.parent)
            shutil.rmtree(new, ignore_errors=True)  # ``new`` now holds the old folder
            return
        aside = target.parent / f".{target.name}.old-{os.getpid()}-{os.urandom(4).hex()}"
        os.rename(target, aside)
        os.rename(new, target)
        fsync_dir(target.parent)
        shutil.rmtree(aside, ignore_errors=True)
        return
    os.rename(new, target)
    fsync_dir(target.parent)


@contextmanager
def building_dir(target: str | os.PathLike, replaceable: Callable[[str], bool]) -> Iterator[Path]:
    """Yield a fresh temporary folder; when the block ends without an error, swap it into place
    at ``target``. On an error the temporary folder is removed and ``target`` is untouched.

    ``replaceable(name)`` says whether an entry of an existing ``target`` belongs to what is
    being rebuilt; a ``target`` holding anything else is refused rather than deleted.
    """
    target = Path(target)
    if target.exists():
        if not target.is_dir():
            raise FileExistsError(f"{target}: expected a folder to build into, got a file")
        foreign = sorted(p.name for p in target.iterdir() if not replaceable(p.name))
        if foreign:
            raise FileExistsError(f"{target}: refusing to replace a folder that holds files it "
                                  f"did not write: {foreign[:5]}; pick another folder")
    target.parent.mkdir(parents=True, exist_ok=True)
    _sweep(target)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.tmp-{os.getpid()}-",
                                dir=target.parent))
    try:
        yield tmp
        os.chmod(tmp, 0o755 & ~_umask())  # mkdtemp makes 0700 folders
        _fsync_tree(tmp)
        replace_dir(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
