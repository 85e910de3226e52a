"""The adapter protocol: how any first stage plugs into TRNet.

An adapter turns ``(predictor, batch)`` into ``(Proposals, SceneContext)`` in one scene frame.
That is the whole contract. ``TRNet.wrap`` picks an adapter for you when the predictor is a
bundled one (HiVT, PGP, the built-in predictor) or when it exposes ``trnet_adapter()``.

Two generic adapters cover most custom models:

* :class:`CallableAdapter` wraps a plain function ``fn(predictor, batch) -> (Proposals,
  SceneContext)``.
* :class:`HookAdapter` is for predictors that do not return their per-mode features: it registers a
  forward hook on a named submodule, runs the predictor, and hands the captured output to your
  ``build`` function together with the predictor's return value.

Optional adapter methods, looked up with ``getattr``:

* ``targets(batch) -> (future [B,N,F,2], future_mask [B,N,F])``: the ground truth in the same scene
  frame, so that :meth:`trnet.TwoStage.loss` can be called on a batch.
* ``matches(predictor) -> bool`` (a classmethod/staticmethod): duck-typed detection for
  auto-selection.

When the predictor is trained end to end, an adapter reports the first stage's own loss in
``Proposals.first_stage_loss`` (the paper's ``L_reg_pro + L_cls_pro``).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

from torch import Tensor, nn

from trnet.types import Proposals, SceneContext

AdapterOutput = tuple[Proposals, SceneContext]

# The bundled first stages, by CLI name: (module, adapter class, loader of a weights folder).
# Imported only when used, so that `import trnet` stays light.
BUNDLED: dict[str, tuple[str, str, str]] = {
    "baseline": ("trnet.adapters.baseline", "BaselineAdapter", "load_first_stage"),
    "cv": ("trnet.adapters.constant_velocity", "ConstantVelocityAdapter", "load_first_stage"),
    "hivt": ("trnet.adapters.hivt", "HiVTAdapter", "load_first_stage"),
    "pgp": ("trnet.adapters.pgp", "PGPAdapter", "load_first_stage"),
}


@runtime_checkable
class Adapter(Protocol):
    """``adapter(predictor, batch) -> (Proposals, SceneContext)``, both in one scene frame."""

    def __call__(self, predictor: nn.Module, batch: Any) -> AdapterOutput: ...


class CallableAdapter:
    """Wrap a plain function ``fn(predictor, batch) -> (Proposals, SceneContext)``.

    Args:
        fn: the function.
        targets: ``targets(batch) -> (future [B,N,F,2], future_mask [B,N,F])``, the ground truth
            in the proposals' scene frame; needed by :func:`trnet.evaluate` and by
            :meth:`trnet.TwoStage.loss` on a batch (optional for inference).
    """

    def __init__(self, fn: Callable[[nn.Module, Any], AdapterOutput],
                 targets: Callable[[Any], tuple[Tensor, Tensor]] | None = None) -> None:
        self.fn = fn
        if targets is not None:
            self.targets = targets

    def __call__(self, predictor: nn.Module, batch: Any) -> AdapterOutput:
        out = self.fn(predictor, batch)
        return _check_output(out, type(self).__name__)

    def __repr__(self) -> str:
        return f"CallableAdapter({getattr(self.fn, '__qualname__', self.fn)!r})"


class HookAdapter:
    """Capture per-mode features from a named submodule with a forward hook.

    Args:
        module_name: dotted name of the submodule (as in ``predictor.named_modules()``) whose
            forward output holds the per-mode features.
        build: ``build(batch, output, captured) -> (Proposals, SceneContext)`` where ``output`` is
            what ``run`` returned and ``captured`` is the hooked submodule's output.
        run: ``run(predictor, batch) -> output``; default ``predictor(batch)``.
        targets: optional ``targets(batch) -> (future, future_mask)``.

    The hook lives only for the duration of one call, so the predictor is left as it was.
    """

    def __init__(self, module_name: str,
                 build: Callable[[Any, Any, Any], AdapterOutput],
                 run: Callable[[nn.Module, Any], Any] | None = None,
                 targets: Callable[[Any], tuple[Tensor, Tensor]] | None = None) -> None:
        self.module_name = module_name
        self.build = build
        self.run = run or (lambda predictor, batch: predictor(batch))
        if targets is not None:
            self.targets = targets

    def __call__(self, predictor: nn.Module, batch: Any) -> AdapterOutput:
        modules = dict(predictor.named_modules())
        if self.module_name not in modules:
            near = [n for n in modules if n and self.module_name.split(".")[-1] in n][:5]
            raise ValueError(
                f"HookAdapter.module_name: expected a submodule of {type(predictor).__name__}, "
                f"got {self.module_name!r}" + (f" (similar names: {near})" if near else ""))
        captured: list[Any] = []
        handle = modules[self.module_name].register_forward_hook(
            lambda _m, _i, out: captured.append(out))
        try:
            output = self.run(predictor, batch)
        finally:
            handle.remove()
        if not captured:
            raise RuntimeError(f"HookAdapter: submodule {self.module_name!r} was not called "
                               "during the forward pass")
        return _check_output(self.build(batch, output, captured[-1]), type(self).__name__)


TARGETS_RETURN = ("(future [B,N,F,2], future_mask [B,N,F]): the ground truth in the same scene "
                  "frame and [B,N] layout as the proposals")


def targets_of(adapter: Any, where: str) -> Callable[[Any], tuple[Tensor, Tensor]]:
    """The adapter's ``targets(batch)``, or a ``ValueError`` for ``where`` (the caller, e.g.
    ``"trnet.evaluate"``) saying how to give one: ``CallableAdapter(fn, targets=...)`` for a
    plain function, ``HookAdapter(..., targets=...)``, or a ``targets`` method on an adapter
    class."""
    targets = getattr(adapter, "targets", None)
    if callable(targets):
        return targets
    if isinstance(adapter, CallableAdapter):
        how = (f"wrap your function as CallableAdapter(fn, targets=targets), where "
               f"targets(batch) returns {TARGETS_RETURN}")
    elif isinstance(adapter, HookAdapter):
        how = (f"pass HookAdapter(..., targets=targets), where targets(batch) returns "
               f"{TARGETS_RETURN}")
    else:
        how = (f"give {type(adapter).__name__} a targets(batch) method returning "
               f"{TARGETS_RETURN}, or wrap a plain function as CallableAdapter(fn, "
               "targets=targets)")
    raise ValueError(f"{where}: expected an adapter with targets(batch) for the ground truth, "
                     f"got {adapter!r} without one; {how}")


def _check_output(out: Any, who: str) -> AdapterOutput:
    if (not isinstance(out, tuple) or len(out) != 2 or not isinstance(out[0], Proposals)
            or not isinstance(out[1], SceneContext)):
        raise TypeError(f"{who}: expected the adapter to return (Proposals, SceneContext), "
                        f"got {type(out).__name__}")
    return out


def resolve_adapter(predictor: nn.Module, adapter: Any = None) -> Adapter:
    """Pick the adapter for ``predictor``: the one given, ``predictor.trnet_adapter()``, or a
    bundled adapter whose ``matches(predictor)`` is True. A plain callable becomes a
    :class:`CallableAdapter`."""
    if adapter is not None:
        if isinstance(adapter, (CallableAdapter, HookAdapter)) or hasattr(adapter, "matches"):
            return adapter
        if callable(adapter):
            return adapter if _is_adapter_object(adapter) else CallableAdapter(adapter)
        raise TypeError(f"adapter: expected a callable (predictor, batch) -> (Proposals, "
                        f"SceneContext), got {type(adapter).__name__}")
    if hasattr(predictor, "trnet_adapter"):
        return predictor.trnet_adapter()
    tried = []
    for module, name, _ in BUNDLED.values():
        try:
            cls = getattr(importlib.import_module(module), name)
        except (ImportError, AttributeError):
            continue
        tried.append(name)
        if cls.matches(predictor):
            return cls()
    raise ValueError(
        f"adapter: no bundled adapter recognises a {type(predictor).__name__} (tried "
        f"{', '.join(tried) or 'none'}). Pass adapter=fn with fn(predictor, batch) -> "
        "(Proposals, SceneContext), or a trnet.HookAdapter; see docs/adapters.md")


def _is_adapter_object(obj: Any) -> bool:
    # A class instance with __call__ (not a bare function) is taken as a full adapter.
    return not hasattr(obj, "__code__") and callable(obj)


# --------------------------------------------------------------------------------------------
# First stages: a predictor, its adapter and how to batch scenes for it
# --------------------------------------------------------------------------------------------
class FirstStage:
    """A loaded first stage: the module, its adapter, and how to batch scenes for it."""

    def __init__(self, predictor: nn.Module, adapter: Any,
                 make_batch: Callable[[Sequence[Any]], Any]) -> None:
        self.predictor, self.adapter, self.make_batch = predictor, adapter, make_batch


def check_adapter_name(name: str) -> None:
    """``ValueError`` unless ``name`` is a bundled first stage (:data:`BUNDLED`) or has the
    form ``MODULE:CALLABLE`` (only checked for its form here: importing it is
    :func:`load_first_stage`'s job)."""
    if ":" in name:
        module, _, fn = name.partition(":")
        if module and fn:
            return
        raise ValueError(f"--adapter {name}: expected MODULE:CALLABLE with both parts, e.g. "
                         "mypackage.stage:load (CALLABLE(weights_dir) -> trnet.FirstStage)")
    if name not in BUNDLED:
        raise ValueError(f"unknown adapter {name}; bundled: {', '.join(sorted(BUNDLED))}; or "
                         "MODULE:CALLABLE (CALLABLE(weights_dir) -> trnet.FirstStage)")


def load_first_stage(name: str, directory: str | Path | None) -> FirstStage:
    """A first stage by name: a bundled one (:data:`BUNDLED`), or your own as an import
    path ``"package.module:function"``, where ``function(directory) -> FirstStage`` builds it
    from its weights folder (``directory``, ``None`` when no ``--weights`` was given)."""
    check_adapter_name(name)
    if ":" in name:
        module, _, fn = name.partition(":")
        try:
            loader = getattr(importlib.import_module(module), fn)
        except (ImportError, AttributeError) as e:
            raise ImportError(f"--adapter {name}: cannot import {fn!r} from {module!r} ({e}); "
                              "expected MODULE:CALLABLE with CALLABLE(weights_dir) -> "
                              "trnet.FirstStage") from e
        first = loader(directory)
        if not isinstance(first, FirstStage):
            raise TypeError(f"--adapter {name}: expected {fn}(weights_dir) to return a "
                            f"trnet.FirstStage, got {type(first).__name__}")
        return first
    module, _, fn = BUNDLED[name]
    try:
        loader = getattr(importlib.import_module(module), fn)
    except (ImportError, AttributeError) as e:
        raise ImportError(f"--adapter {name}: {module}.{fn} is not available ({e})") from e
    return loader(directory)
