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

    def set_postfix_str(self, s: str) -> None:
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
