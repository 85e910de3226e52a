"""trnet: TRNet trajectory refinement (R-Pred, ICCV 2023) as a second stage for any predictor.

    from trnet import TRNet
    model = TRNet.wrap(my_predictor, adapter=my_adapter)   # -> TwoStage
    refined = model(batch)                                 # -> Refined
    print(trnet.format_table(trnet.evaluate(model, val_batches)))  # before/after + bootstrap
"""

from trnet._version import __version__
from trnet.adapter import Adapter, CallableAdapter, HookAdapter
from trnet.config import TRNetConfig
from trnet.model import TRNet
from trnet.twostage import TwoStage
from trnet.types import Proposals, Refined, SceneContext

__all__ = [
    "Adapter",
    "CallableAdapter",
    "HookAdapter",
    "Proposals",
    "Refined",
    "SceneContext",
    "TRNet",
    "TRNetConfig",
    "TwoStage",
    "__version__",
    "evaluate",
    "format_table",
]


def __getattr__(name: str):  # type: ignore[no-untyped-def]
    """``trnet.evaluate`` / ``trnet.format_table`` (:mod:`trnet.evaluation`), imported on first
    use so that ``import trnet`` stays light."""
    if name in ("evaluate", "format_table"):
        import importlib

        return getattr(importlib.import_module("trnet.evaluation"), name)
    raise AttributeError(f"module 'trnet' has no attribute {name!r}")
