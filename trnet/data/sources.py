"""Load scenes from a source spec (``av1:DIR``, ``scenarionet:DIR``, ``av2:DIR``, ``sim:DIR``,
``scenes:DIR``, ``compact:FILE``) and split them deterministically.

``scenes:DIR`` is a folder written by :func:`trnet.data.store.save_scenes`. The map spec
``navmap:MAPDIR`` adds Argoverse 1 navigation-map roads (AV1 only).
"""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Callable, Sequence
from typing import Any

from trnet.data.av1 import natural_key
from trnet.data.scene import Scene, SkipReport

KINDS = ("av1", "scenarionet", "av2", "sim", "scenes", "compact")
_SPEC_FORMS = tuple(f"{k}:{'FILE' if k == 'compact' else 'DIR'}" for k in KINDS)
AV1_SPLIT = (2400, 500)  # train / held-out of the 2,900 AV1 sequences, in id order


def parse_spec(spec: str) -> tuple[str, str]:
    """``"kind:PATH"`` -> ``(kind, PATH)``; the path may itself contain ``:``."""
    kind, sep, path = str(spec).partition(":")
    if not sep or kind not in KINDS or not path:
        raise ValueError(f"data spec: expected one of {', '.join(_SPEC_FORMS)}, got {spec!r}")
    return kind, path


def _optional_reader(module: str, func: str) -> Callable[..., Any]:
    try:
        mod = importlib.import_module(module)
    except ImportError as e:
        raise ImportError(f"data spec: the reader {module} is not available ({e})") from e
    fn = getattr(mod, func, None)
    if fn is None:
        raise ImportError(f"data spec: expected {module}.{func}(dir, ...) -> (scenes, report), "
                          f"but {module} has no {func}")
    return fn


def _call(fn: Callable[..., Any], path: str, **kwargs: Any) -> tuple[list[Scene], SkipReport, set]:
    """Call a reader with the keyword arguments its signature accepts; returns what it took."""
    params = inspect.signature(fn).parameters
    takes_all = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    given = {k: v for k, v in kwargs.items() if takes_all or k in params}
    out = fn(path, **given)
    if not (isinstance(out, tuple) and len(out) == 2):
        raise TypeError(f"{fn.__module__}.{fn.__name__}: expected (scenes, report), got "
                        f"{type(out).__name__}")
    scenes, report = out
    return list(scenes), SkipReport.coerce(report), set(given)


def load_scenes(spec: str, map_spec: str | None = None, past: int = 20, future: int = 30,
                limit: int | None = None, progress: bool = True, **options: Any,
                ) -> tuple[list[Scene], SkipReport]:
    """Read the scenes of ``spec``.

    Args:
        spec: ``av1:DIR``, ``scenarionet:DIR``, ``av2:DIR``, ``sim:DIR``, ``scenes:DIR``
            or ``compact:FILE`` (:mod:`trnet.data.compact`).
        map_spec: ``navmap:MAPDIR`` (AV1 only), or ``None``.
        past, future: steps of history (including the current step) and of future. AV1 uses
            them to check the target's track (current index ``past - 1``); ScenarioNet cuts
            windows of this size; AV2 / sim readers receive them if they accept them.
        limit: read at most this many files (scenes for ``scenes:``).
        progress: show a tqdm bar when tqdm is installed.
        options: reader-specific keywords, e.g. ``stride``, ``rate_hz``, ``min_displacement``,
            ``map_radius`` for ScenarioNet, ``map_radius`` for AV1.

    Returns:
        ``(scenes, report)``, the report counting what was left out and why.
    """
    kind, path = parse_spec(spec)
    if map_spec is not None and kind != "av1":
        raise ValueError(f"map spec {map_spec!r}: expected no map for {kind!r} sources (the "
                         f"navigation map is for av1:DIR; {kind} scenes carry their own map)")
    if kind == "av1":
        from trnet.data.av1 import read_av1_dir
        from trnet.data.navmap import parse_map_spec
        navmap = parse_map_spec(map_spec) if map_spec is not None else None
        return read_av1_dir(path, map=navmap, past=past, future=future, limit=limit,
                            progress=progress, **options)
    if kind == "scenarionet":
        from trnet.data.scenarionet import read_scenarionet_dir
        return read_scenarionet_dir(path, past=past, future=future, limit=limit,
                                    progress=progress, **options)
    if kind in ("compact", "scenes"):  # trnet's own stores: no reader options
        if options:
            raise TypeError(f"{kind}:{'FILE' if kind == 'compact' else 'DIR'} takes no reader "
                            f"options, got {sorted(options)}")
        if kind == "compact":
            from trnet.data.compact import load_compact as load
        else:
            from trnet.data.store import load_scenes_dir as load
        scenes, report = load(path)
        if limit is not None:
            scenes = scenes[:limit]
            report.kept = len(scenes)
        return scenes, report
    module, func = {"av2": ("trnet.data.av2", "read_av2_dir"),
                    "sim": ("trnet.data.sim", "load_sim_dir")}[kind]
    fn = _optional_reader(module, func)
    scenes, report, taken = _call(fn, path, past=past, future=future, limit=limit,
                                  progress=progress, **options)
    unknown = set(options) - taken
    if unknown:
        raise TypeError(f"{module}.{func}: does not accept the options {sorted(unknown)}")
    if limit is not None and "limit" not in taken and len(scenes) > limit:
        scenes = scenes[:limit]
        report.kept = len(scenes)
    return scenes, report


def split_key(scene: Scene) -> str:
    """What a split keeps together: ``meta["scenario_id"]`` (all windows of one recorded
    scenario) when present, else the scene id."""
    return str(scene.meta.get("scenario_id", scene.scene_id))


def split_scenes(scenes: Sequence[Scene], n_train: int,
                 key: Callable[[Scene], str] = split_key) -> tuple[list[Scene], list[Scene]]:
    """Deterministic split: order the groups (``key``) naturally (``"2" < "10"``), the first
    ``n_train`` groups train, the rest are held out. Within a part, scenes keep that order.

    For AV1 (``AV1_SPLIT``): the first 2,400 sequence ids train, the last 500 are held out.
    """
    groups = sorted({key(s) for s in scenes}, key=natural_key)
    if not 0 <= n_train <= len(groups):
        raise ValueError(f"split_scenes(n_train): expected 0..{len(groups)} (the number of "
                         f"groups), got {n_train}")
    train_keys = set(groups[:n_train])
    ordered = sorted(scenes, key=lambda s: (natural_key(key(s)), natural_key(s.scene_id)))
    return ([s for s in ordered if key(s) in train_keys],
            [s for s in ordered if key(s) not in train_keys])
