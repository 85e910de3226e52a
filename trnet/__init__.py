"""trnet: TRNet trajectory refinement (R-Pred, ICCV 2023) as a second stage for any predictor.

    from trnet import TRNet
    model = TRNet.wrap(my_predictor, adapter=my_adapter)   # -> TwoStage
    refined = model(batch)                                 # -> Refined
"""

__version__ = "0.1.0"

from trnet.adapter import Adapter, CallableAdapter, HookAdapter  # noqa: E402
from trnet.config import TRNetConfig  # noqa: E402
from trnet.model import TRNet  # noqa: E402
from trnet.twostage import TwoStage  # noqa: E402
from trnet.types import Proposals, Refined, SceneContext  # noqa: E402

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
