"""``--device``: where the first stage, the head and the batches run.

:func:`resolve_device` reads ``cpu``, ``cuda`` or ``cuda:N`` and refuses a CUDA device that this
machine does not have, with one line naming ``--device``, the expected and the actual value.
:func:`to_device` moves a batch (a tensor, a trnet dataclass, a dict, list or tuple of them) with
``non_blocking=True``; on the CPU it returns the object itself, so the CPU path is unchanged.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import torch
from torch import Tensor

DEVICE_HELP = "cpu (default), cuda or cuda:N: where the model and the batches run"


def resolve_device(value: str | torch.device | None, option: str = "--device") -> torch.device:
    """``value`` (default ``cpu``) as a :class:`torch.device`; ``ValueError`` for anything but
    ``cpu``, ``cuda`` and ``cuda:N``, and for a CUDA device this machine does not have."""
    if value is None:
        return torch.device("cpu")
    text = str(value)
    try:
        dev = torch.device(text)
    except (RuntimeError, ValueError):
        dev = None
    if dev is None or dev.type not in ("cpu", "cuda") or (dev.type == "cpu" and dev.index):
        raise ValueError(f"{option}: expected cpu, cuda or cuda:N, got {text!r}")
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            why = ("this torch is built without CUDA" if torch.version.cuda is None
                   else "no CUDA device is visible")
            raise ValueError(f"{option}: expected cpu on this machine (torch.cuda.is_available() "
                             f"is False: {why}, torch {torch.__version__}), got {text!r}")
        count = torch.cuda.device_count()
        if dev.index is not None and dev.index >= count:
            raise ValueError(f"{option}: expected cuda or cuda:0 to cuda:{count - 1} "
                             f"({count} CUDA device(s) visible), got {text!r}")
    return dev


def is_cuda(device: str | torch.device | None) -> bool:
    return device is not None and torch.device(device).type == "cuda"


def to_device(obj: Any, device: str | torch.device | None, pin: bool = False) -> Any:
    """``obj`` with every tensor on ``device`` (``non_blocking=True``; with ``pin``, a CPU tensor
    is first put in pinned memory, so that the copy is asynchronous). ``device`` ``None`` or the
    CPU with the tensors already there: ``obj`` itself."""
    if device is None:
        return obj
    device = torch.device(device)
    if device.type == "cpu" and not _any_off_cpu(obj):
        return obj
    return _move(obj, device, pin and device.type == "cuda")


def _any_off_cpu(obj: Any) -> bool:
    if isinstance(obj, Tensor):
        return obj.device.type != "cpu"
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return any(_any_off_cpu(getattr(obj, f.name)) for f in dataclasses.fields(obj))
    if isinstance(obj, dict):
        return any(_any_off_cpu(v) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return any(_any_off_cpu(v) for v in obj)
    return False


def _move(obj: Any, device: torch.device, pin: bool) -> Any:
    if isinstance(obj, Tensor):
        if pin and obj.device.type == "cpu" and not obj.is_pinned():
            obj = obj.pin_memory()
        return obj.to(device, non_blocking=True)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        changes = {}
        for f in dataclasses.fields(obj):
            if not f.init:
                continue
            v = getattr(obj, f.name)  # tensors and nested dataclasses; lists stay shared
            if not (isinstance(v, Tensor) or (dataclasses.is_dataclass(v)
                                              and not isinstance(v, type))):
                continue
            moved = _move(v, device, pin)
            if moved is not v:
                changes[f.name] = moved
        return dataclasses.replace(obj, **changes) if changes else obj
    if isinstance(obj, dict):
        return type(obj)((k, _move(v, device, pin)) for k, v in obj.items())
    if isinstance(obj, tuple) and hasattr(obj, "_fields"):  # a NamedTuple
        return type(obj)(*(_move(v, device, pin) for v in obj))
    if isinstance(obj, (list, tuple)):
        return type(obj)(_move(v, device, pin) for v in obj)
    return obj
