"""trnet: TRNet trajectory refinement (R-Pred, ICCV 2023) as a second stage for any predictor.

    from trnet import TRNet
    model = TRNet.wrap(my_predictor, adapter=my_adapter)   # -> TwoStage
    refined = model(batch)                                 # -> Refined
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
]
