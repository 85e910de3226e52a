"""A restricted unpickler for foreign data pickles (ScenarioNet): numpy arrays and builtin
containers, nothing else.

``pickle`` runs code: every global a pickle names is imported and may be called. This unpickler
resolves only the globals on an allow-list (what numpy needs to rebuild arrays, dtypes and
scalars, plain builtin types, ``collections`` containers, and ``_codecs.encode``, which
protocol-2 pickles use to spell bytes); any other global raises
:class:`ForbiddenGlobalError` *before* it is imported or called. Persistent ids are refused too.

Allowed callables cannot be made to allocate what the file does not hold: ``bytes`` and
``bytearray`` refuse a size argument (``bytes(10**9)`` is a 30-byte pickle that would zero a
gigabyte), and ``range`` is capped at :data:`MAX_RANGE` items (``list(range(n))`` likewise).
Arguments that are data (a ``str`` with an encoding, a list of ints) are accepted.
"""

from __future__ import annotations

import _compat_pickle
import codecs
import collections
import io
import os
import pickle
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from trnet.errors import TrnetError

MAX_RANGE = 1_000_000  # items a pickled range() may span


class ForbiddenGlobalError(pickle.UnpicklingError, TrnetError):
    """The pickle names a global outside the allow-list."""

    def __init__(self, module: str, name: str, source: str) -> None:
        super().__init__(f"{source}: refusing to unpickle the global {module}.{name}: only numpy "
                         f"arrays and builtin containers are allowed (is this file a data "
                         f"pickle from a trusted source?)")
        self.module, self.name, self.source = module, name, source


def _numpy_attr(path: str) -> Callable[[], Any]:
    """Resolve ``numpy._core.<...>`` (numpy 2) or ``numpy.core.<...>`` (numpy 1) lazily."""
    def get() -> Any:
        mod, _, attr = path.rpartition(".")
        for root in ("numpy._core", "numpy.core"):
            try:
                module = __import__(f"{root}.{mod}", fromlist=[attr])
                return getattr(module, attr)
            except (ImportError, AttributeError):
                continue
        raise pickle.UnpicklingError(f"numpy has no {path}")
    return get


_NUMPY_CORE = {
    "multiarray._reconstruct": _numpy_attr("multiarray._reconstruct"),
    "multiarray.scalar": _numpy_attr("multiarray.scalar"),
    "numeric._frombuffer": _numpy_attr("numeric._frombuffer"),
}

def _no_size(t: type) -> Callable[..., Any]:
    """``t`` (``bytes`` / ``bytearray``) that refuses an integer size argument."""
    def make(*args: Any) -> Any:
        if args and isinstance(args[0], int):
            raise pickle.UnpicklingError(f"refusing {t.__name__}({args[0]!r}): a size argument "
                                         f"allocates memory the file does not hold")
        return t(*args)
    make.__name__ = t.__name__
    return make


def _capped_range(*args: Any) -> range:
    r = range(*args)
    if len(r) > MAX_RANGE:
        raise pickle.UnpicklingError(f"refusing range{args!r}: {len(r)} items, more than "
                                     f"{MAX_RANGE}")
    return r


ALLOWED: dict[tuple[str, str], Callable[[], Any]] = {
    ("numpy", "ndarray"): lambda: np.ndarray,
    ("numpy", "dtype"): lambda: np.dtype,
    **{(f"{root}.{k.split('.')[0]}", k.split(".")[1]): v
       for root in ("numpy.core", "numpy._core") for k, v in _NUMPY_CORE.items()},
    # protocol 0-2 pickles spell bytes as _codecs.encode(str, "latin1")
    ("_codecs", "encode"): lambda: codecs.encode,
    ("collections", "defaultdict"): lambda: collections.defaultdict,
    ("collections", "OrderedDict"): lambda: collections.OrderedDict,
    ("collections", "deque"): lambda: collections.deque,
    **{("builtins", t.__name__): (lambda t=t: t)
       for t in (int, float, complex, bool, str, list, tuple, dict, set, frozenset, slice)},
    ("builtins", "bytes"): lambda: _no_size(bytes),
    ("builtins", "bytearray"): lambda: _no_size(bytearray),
    ("builtins", "range"): lambda: _capped_range,
}


class SafeUnpickler(pickle.Unpickler):
    """``pickle.Unpickler`` that only resolves :data:`ALLOWED` globals.

    Args:
        file: a binary file object.
        source: a name for error messages (the file path).
    """

    def __init__(self, file: Any, source: str = "<pickle>") -> None:
        super().__init__(file)
        self.source = source

    def find_class(self, module: str, name: str) -> Any:
        # Python 2 names (protocol <= 2), as the stock unpickler maps them with fix_imports
        if (module, name) in _compat_pickle.NAME_MAPPING:
            module, name = _compat_pickle.NAME_MAPPING[(module, name)]
        elif module in _compat_pickle.IMPORT_MAPPING:
            module = _compat_pickle.IMPORT_MAPPING[module]
        resolve = ALLOWED.get((module, name))
        if resolve is None:
            raise ForbiddenGlobalError(module, name, self.source)
        return resolve()

    def persistent_load(self, pid: Any) -> Any:
        raise pickle.UnpicklingError(f"{self.source}: refusing persistent id {pid!r}")


def safe_load(path: str | os.PathLike) -> Any:
    """Unpickle ``path`` with :class:`SafeUnpickler`."""
    p = Path(path)
    with open(p, "rb") as fh:
        return SafeUnpickler(fh, str(p)).load()


def safe_loads(data: bytes, source: str = "<bytes>") -> Any:
    """Unpickle ``data`` with :class:`SafeUnpickler`."""
    return SafeUnpickler(io.BytesIO(data), source).load()
