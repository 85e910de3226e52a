"""Listing a reader's input files without dropping any silently: a symlink loop, a broken link
or an unreadable entry is counted in the reader's :class:`~trnet.data.scene.SkipReport` (or
raised, when there is no report, i.e. in strict mode)."""

from __future__ import annotations

import errno
import os
import stat
from collections.abc import Callable, Iterable
from pathlib import Path

from trnet.data.scene import SkipReport
from trnet.errors import DataError


def regular_files(candidates: Iterable[Path], report: SkipReport | None,
                  name: Callable[[Path], str] = lambda p: p.name) -> list[Path]:
    """The ``candidates`` that are regular files (following links). The others that are links
    or unreadable are counted under ``symlink_loop``, ``broken_symlink`` or ``unreadable`` in
    ``report``, or raised as :class:`~trnet.errors.DataError` when ``report`` is None; folders
    and other non-files are not inputs and are passed over."""
    out = []
    for p in candidates:
        try:
            mode = os.stat(p).st_mode
        except OSError as e:
            if e.errno == errno.ELOOP:
                reason, why = "symlink_loop", "a symlink loop"
            elif os.path.islink(p):
                reason, why = "broken_symlink", "a symlink to nothing"
            else:
                reason, why = "unreadable", f"unreadable ({e.strerror})"
            if report is None:
                raise DataError(f"{p}: expected a readable file, got {why}", path=p,
                                reason=reason) from None
            report.add(reason, name(p))
            continue
        if stat.S_ISREG(mode):
            out.append(p)
    return out
