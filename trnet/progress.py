"""Progress bars through tqdm when it is installed (the optional extra), else a quiet fallback."""

from __future__ import annotations

import sys
import time
from collections.abc import Iterable, Iterator
from typing import TypeVar

T = TypeVar("T")


class _Plain:
    """A minimal stand-in for tqdm: prints a line every ``every`` seconds to stderr."""

    def __init__(self, iterable, desc="", total=None, disable=False, every=10.0):  # type: ignore
        self.iterable, self.desc, self.disable, self.every = iterable, desc, disable, every
        self.total = total if total is not None else getattr(iterable, "__len__", lambda: None)()
        self.postfix = ""
        self.n = 0

    def set_postfix_str(self, s: str, refresh: bool = True) -> None:
        self.postfix = s

    def __iter__(self) -> Iterator:
        t0 = last = time.time()
        for item in self.iterable:
            yield item
            self.n += 1
            now = time.time()
            if not self.disable and now - last > self.every:
                last = now
                tot = f"/{self.total}" if self.total else ""
                print(f"{self.desc}: {self.n}{tot} ({self.n / (now - t0):.1f} it/s) "
                      f"{self.postfix}", file=sys.stderr)

    def update(self, n: int = 1) -> None:
        """Manual mode (``iterable=None``): ``n`` more items done."""
        self.n += n
        now = time.time()
        self._t0 = getattr(self, "_t0", now)
        self._last = getattr(self, "_last", now)
        if not self.disable and now - self._last > self.every:
            self._last = now
            tot = f"/{self.total}" if self.total else ""
            print(f"{self.desc}: {self.n}{tot} ({self.n / max(1e-9, now - self._t0):.1f} it/s) "
                  f"{self.postfix}", file=sys.stderr)

    def close(self) -> None:
        pass


def progress_bar(iterable: Iterable[T], desc: str = "", total: int | None = None,
                 disable: bool = False):  # type: ignore[no-untyped-def]
    try:
        from tqdm.auto import tqdm

        return tqdm(iterable, desc=desc, total=total, disable=disable, dynamic_ncols=True,
                    file=sys.stderr, mininterval=0.5 if sys.stderr.isatty() else 30.0)
    except ImportError:
        return _Plain(iterable, desc=desc, total=total, disable=disable)


def step_bar(desc: str = "", total: int | None = None, disable: bool = False):  # type: ignore
    """A bar advanced by hand, ``bar.update(1)`` after each step (a training batch), so that
    its count is the steps *done*, not the steps fetched."""
    try:
        from tqdm.auto import tqdm

        return tqdm(desc=desc, total=total, disable=disable, dynamic_ncols=True,
                    file=sys.stderr, mininterval=0.5 if sys.stderr.isatty() else 30.0)
    except ImportError:
        return _Plain(None, desc=desc, total=total, disable=disable)
