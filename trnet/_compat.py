"""Old module paths, kept for one release: importing one warns (``DeprecationWarning``) and
gives a module that forwards every attribute to the new home of its contents.

``python -m OLD`` runs the new module's ``main()``. The table below is the whole list; each
entry names the modules an old path's contents moved to, searched in order.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import sys
import types
import warnings
from typing import Any

MOVED: dict[str, tuple[str, ...]] = {
    "trnet.ops": ("trnet.model.masks",),
    "trnet.dense": ("trnet.model.neighbours",),
    "trnet.smartrefine": ("trnet.heads.smartrefine",),
    "trnet.atomic": ("trnet.io.atomic",),
    "trnet.tensorfile": ("trnet.io.tensorfile",),
    "trnet.checkpoint": ("trnet.io.checkpoint", "trnet.io.atomic"),
    "trnet.shards": ("trnet.io.shards",),
    "trnet.provenance": ("trnet.io.provenance",),
    "trnet.cache": ("trnet.io.cache",),
    "trnet.train": ("trnet.training.loop",),
    "trnet.jobs": ("trnet.adapter", "trnet.training.jobs", "trnet.evaluation.evaluators",
                   "trnet.io.weights", "trnet.data.batch"),
    "trnet.metrics": ("trnet.evaluation.metrics",),
    "trnet.viz": ("trnet.evaluation.pictures",),
    "trnet.export": ("trnet.deploy.export",),
    "trnet.demo": ("trnet.cli.demo",),
    "trnet.data.cli": ("trnet.cli.data",),
    "trnet.latency": ("trnet.bench.latency",),
    "trnet.neighbour_stats": ("trnet.bench.neighbours",),
    "trnet.baseline": ("trnet.adapters.baseline",),
    "trnet.constant_velocity": ("trnet.adapters.constant_velocity",),
    "trnet.adapters.hivt.bench": ("trnet.bench.hivt",),
    "trnet.adapters.hivt.train_bench": ("trnet.bench.hivt_train",),
    "trnet.adapters.hivt.synthetic": ("trnet.bench.synthetic",),
}
# Names renamed on the way: (old module, old name) -> (new module, new name).
RENAMED: dict[tuple[str, str], tuple[str, str]] = {
    ("trnet.jobs", "FIRST_STAGES"): ("trnet.adapter", "BUNDLED"),
    ("trnet.jobs", "baseline_first_stage"): ("trnet.adapters.baseline", "load_first_stage"),
    ("trnet.jobs", "cv_first_stage"): ("trnet.adapters.constant_velocity", "load_first_stage"),
}


class _Forwarding(types.ModuleType):
    """An old module: attributes come from its new modules."""

    def __getattr__(self, name: str) -> Any:
        old = self.__spec__.name  # type: ignore[union-attr]
        targets = MOVED[old]
        if (old, name) in RENAMED:
            module, new_name = RENAMED[old, name]
            return getattr(importlib.import_module(module), new_name)
        for target in targets:
            mod = importlib.import_module(target)
            if hasattr(mod, name):
                return getattr(mod, name)
        raise AttributeError(f"module {old!r} (moved to {', '.join(targets)}) has no "
                             f"attribute {name!r}")


class _Loader(importlib.abc.Loader):
    def create_module(self, spec: importlib.machinery.ModuleSpec) -> types.ModuleType:
        return _Forwarding(spec.name)

    def exec_module(self, module: types.ModuleType) -> None:
        name = module.__spec__.name  # type: ignore[union-attr]
        warnings.warn(f"{name} moved to {MOVED[name][0]}; the old path goes in the next release",
                      DeprecationWarning, stacklevel=2)

    # runpy (python -m) asks for the code to run as __main__
    def get_code(self, fullname: str) -> types.CodeType:
        new = MOVED[fullname][0]
        src = (f"import importlib, importlib.util, sys, warnings\n"
               f"warnings.warn({fullname!r} ' moved to ' {new!r}, DeprecationWarning)\n"
               f"sys.argv[0] = importlib.util.find_spec({new!r}).origin\n"
               f"raise SystemExit(importlib.import_module({new!r}).main())\n")
        return compile(src, f"<{fullname}>", "exec")

    def is_package(self, fullname: str) -> bool:
        return False


class _Finder(importlib.abc.MetaPathFinder):
    def find_spec(self, fullname: str, path: Any = None, target: Any = None
                  ) -> importlib.machinery.ModuleSpec | None:
        if fullname in MOVED:
            return importlib.machinery.ModuleSpec(fullname, _Loader())
        return None


def install() -> None:
    """Put the finder of old paths on ``sys.meta_path`` (once)."""
    if not any(isinstance(f, _Finder) for f in sys.meta_path):
        sys.meta_path.append(_Finder())
