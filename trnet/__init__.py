"""trnet: TRNet trajectory refinement (R-Pred, ICCV 2023) as a second stage for any predictor.

    import trnet
    model = trnet.wrap(my_predictor, adapter=my_adapter)         # -> TwoStage (= TRNet.wrap)
    refined = model(batch)                                       # -> Refined
    print(trnet.format_table(trnet.evaluate(model, val_batches)))  # before/after + bootstrap

The top level holds the public API and the contract: the types (:mod:`trnet.types`), the config
(:mod:`trnet.config`), the adapter protocol and first stages (:mod:`trnet.adapter`),
:class:`TwoStage` and :func:`wrap` (:mod:`trnet.twostage`) and the errors (:mod:`trnet.errors`).
The subpackages: ``model``, ``heads``, ``io``, ``data``, ``training``, ``evaluation``,
``deploy``, ``cli``, ``bench`` (docs/design.md draws the tree).
"""

from trnet import _compat
from trnet._version import __version__
from trnet.adapter import Adapter, CallableAdapter, FirstStage, HookAdapter
from trnet.config import TRNetConfig
from trnet.evaluation.evaluators import evaluate, format_table
from trnet.model.masks import group_mask, tube_mask
from trnet.model.trnet import TRNet
from trnet.twostage import TwoStage, wrap
from trnet.types import Proposals, Refined, SceneContext

_compat.install()

__all__ = [
    "Adapter",
    "CallableAdapter",
    "FirstStage",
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
    "group_mask",
    "tube_mask",
    "wrap",
]
