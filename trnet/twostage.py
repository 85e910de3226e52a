"""``TwoStage``: a first-stage predictor, its adapter, and a TRNet head, as one ``nn.Module``.

Like torchvision's two-stage detectors, the first stage proposes and the second pools context
around each proposal and refines it. With ``freeze=True`` (the default) the predictor is a fixed
proposal generator: no gradients, always in eval mode (its dropout never turns on), run under
``torch.no_grad``. With ``freeze=False`` everything trains end to end and :meth:`loss` adds the
first stage's own loss that the adapter reports (the paper's ``L_total``).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from trnet.adapter import Adapter, resolve_adapter, targets_of
from trnet.config import TRNetConfig
from trnet.model.trnet import TRNet
from trnet.types import Proposals, Refined, SceneContext


class TwoStage(nn.Module):
    """``predictor`` -> ``adapter`` -> ``trnet``.

    Attributes:
        predictor: the first stage (an ``nn.Module``).
        adapter: turns ``(predictor, batch)`` into ``(Proposals, SceneContext)``.
        trnet: the :class:`~trnet.TRNet` head.
        frozen: whether the predictor is frozen.
    """

    def __init__(self, predictor: nn.Module, adapter: Adapter, trnet: TRNet,
                 freeze: bool = True) -> None:
        super().__init__()
        self.predictor = predictor
        self.adapter = adapter
        self.trnet = trnet
        self.frozen = freeze
        self._saved_requires_grad = {n: p.requires_grad for n, p in predictor.named_parameters()}
        if freeze:
            for p in predictor.parameters():
                p.requires_grad_(False)
            predictor.eval()

    # --- construction ------------------------------------------------------------------------
    @classmethod
    def build(cls, predictor: nn.Module, adapter: Any = None, config: TRNetConfig | None = None,
              freeze: bool = True, example_batch: Any = None) -> TwoStage:
        adapter = resolve_adapter(predictor, adapter)
        if config is None:
            config = infer_config(predictor, adapter, example_batch)
        device = _device_of(predictor)
        return cls(predictor, adapter, TRNet(config).to(device), freeze=freeze)

    @classmethod
    def from_pretrained(cls, directory: str | Path, predictor: nn.Module, adapter: Any = None,
                        freeze: bool = True, map_location: str = "cpu") -> TwoStage:
        head = TRNet.from_pretrained(directory, map_location=map_location)
        return cls(predictor, resolve_adapter(predictor, adapter), head, freeze=freeze)

    def save_pretrained(self, directory: str | Path) -> Path:
        """Write only the TRNet head (see :meth:`trnet.TRNet.save_pretrained`)."""
        return self.trnet.save_pretrained(directory)

    # --- running -----------------------------------------------------------------------------
    def propose(self, batch: Any) -> tuple[Proposals, SceneContext]:
        """Run the first stage through the adapter."""
        if self.frozen:
            self.predictor.eval()
            with torch.no_grad():
                proposals, scene = self.adapter(self.predictor, batch)
            return proposals.detach(), scene
        return self.adapter(self.predictor, batch)

    def forward(self, batch: Any) -> Refined:
        proposals, scene = self.propose(batch)
        return self.trnet(proposals, scene)

    def loss(self, refined: Refined, batch: Any = None, future: Tensor | None = None,
             future_mask: Tensor | None = None) -> dict[str, Tensor]:
        """TRNet's loss, plus the first stage's when training end to end.

        Give ``future``/``future_mask`` directly, or a ``batch`` the adapter's ``targets(batch)``
        understands.
        """
        if future is None:
            if batch is None:
                raise ValueError("TwoStage.loss: expected future=[B,N,F,2] (and future_mask), or "
                                 "a batch and an adapter with a targets(batch) method, got "
                                 "neither")
            future, future_mask = targets_of(self.adapter, "TwoStage.loss(refined, batch)")(batch)
        out = self.trnet.loss(refined, future, future_mask)
        first = refined.proposals.first_stage_loss
        if not self.frozen and first is not None:
            out["first_stage"] = first
            out["total"] = out["total"] + first
        return out

    def train(self, mode: bool = True) -> TwoStage:
        super().train(mode)
        if self.frozen:
            self.predictor.eval()
        return self

    def trainable_parameters(self) -> Iterator[nn.Parameter]:
        """The parameters an optimiser should see: the head's, plus the predictor's when not
        frozen."""
        yield from (p for p in self.parameters() if p.requires_grad)

    def unwrap(self) -> nn.Module:
        """Return the predictor as it was before wrapping (its ``requires_grad`` flags
        restored)."""
        for n, p in self.predictor.named_parameters():
            p.requires_grad_(self._saved_requires_grad.get(n, True))
        return self.predictor


def infer_config(predictor: nn.Module, adapter: Any, example_batch: Any = None,
                 **overrides: Any) -> TRNetConfig:
    """``feature_dim``, ``num_modes`` and ``horizon`` from the adapter's ``infer_config`` hint or
    from running a first batch; otherwise a clear error saying what to pass."""
    hint = getattr(adapter, "config_hint", None)
    if hint is not None:
        sizes = hint(predictor)
        if sizes:
            return TRNetConfig(**{**sizes, **overrides})
    if example_batch is None:
        raise ValueError(
            "TRNet.wrap: cannot infer the TRNet config for a "
            f"{type(predictor).__name__}: pass config=TRNetConfig(feature_dim=D, num_modes=M, "
            "horizon=F) or example_batch=<one batch> so the sizes can be read off the proposals")
    was_training = predictor.training
    predictor.eval()
    with torch.no_grad():
        proposals, _ = resolve_adapter(predictor, adapter)(predictor, example_batch)
    predictor.train(was_training)
    return TRNetConfig(feature_dim=proposals.feature_dim, num_modes=proposals.num_modes,
                       horizon=proposals.horizon, **overrides)


def _device_of(module: nn.Module) -> torch.device:
    for p in module.parameters():
        return p.device
    for b in module.buffers():
        return b.device
    return torch.device("cpu")


def wrap(predictor: nn.Module, adapter: Any = None, config: TRNetConfig | None = None,
         freeze: bool = True, example_batch: Any = None) -> TwoStage:
    """Wrap a first stage and a fresh TRNet head into a :class:`TwoStage` (PEFT's
    ``get_peft_model``). ``adapter``: see :func:`trnet.adapter.resolve_adapter` (default: picked
    for bundled predictors); ``config``: the head's (default: inferred from ``example_batch``);
    ``freeze``: keep the predictor fixed. ``TRNet.wrap`` is this function."""
    return TwoStage.build(predictor, adapter=adapter, config=config, freeze=freeze,
                          example_batch=example_batch)


def _wrap(cls: type, predictor: nn.Module, adapter: Any = None,
          config: TRNetConfig | None = None, freeze: bool = True,
          example_batch: Any = None) -> TwoStage:
    return wrap(predictor, adapter=adapter, config=config, freeze=freeze,
                example_batch=example_batch)


_wrap.__doc__ = wrap.__doc__
# TRNet.wrap delegates to wrap. Set here, beside TwoStage, so that the model never imports this
# module (TRNet is always importable without TwoStage; trnet's __init__ imports both).
TRNet.wrap = classmethod(_wrap)  # type: ignore[attr-defined]
