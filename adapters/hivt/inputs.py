"""Reading HiVT's input fields from a plain mapping or a PyG ``TemporalData`` (duck-typed).

Field names and shapes are the official ``TemporalData``'s (``N`` agents over all scenes of a
batch, ``T`` historical steps, ``L`` lane vectors):

=====================  =============  =====================================================
field                  shape          meaning
=====================  =============  =====================================================
x                      [N,T,2]        per-step displacement (0 at the first step / gaps)
positions              [N,T+H,2]      positions in the scene's HiVT frame (0 where unseen)
edge_index             [2,E]          agent graph, (source, target)
y                      [N,H,2]        future minus the position at T-1 (optional)
padding_mask           [N,T+H]        bool, True where unseen
bos_mask               [N,T]          bool, True where a track (re)starts
rotate_angles          [N]            heading from the last displacement
lane_vectors           [L,2]          lane segment vectors
is_intersections       [L]            0/1
turn_directions        [L]            0 none, 1 left, 2 right
traffic_controls       [L]            0/1
lane_actor_index       [2,E_al]       (lane, agent) pairs
lane_actor_vectors     [E_al,2]       lane segment start minus agent position at T-1
=====================  =============  =====================================================

Batching extras (``batch`` ``[N]``, ``ptr``, ``agent_index``, ``origin``, ``theta``, ...) are
read by the adapter, not the model. Nothing here writes into the caller's object.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

LANE_FIELDS = ("lane_vectors", "is_intersections", "turn_directions", "traffic_controls",
               "lane_actor_index", "lane_actor_vectors")


def get_field(data: Any, name: str) -> Any:
    """``data[name]`` for a mapping, else ``data.name``; ``None`` when absent."""
    if isinstance(data, Mapping):
        return data.get(name)
    value = getattr(data, name, None)
    if value is None and hasattr(data, "__getitem__") and not isinstance(data, (str, bytes)):
        try:
            value = data[name]
        except (KeyError, AttributeError, TypeError, IndexError):
            value = None
    return value


def _fail(name: str, expected: str, actual: object) -> None:
    raise ValueError(f"HiVT input {name!r}: expected {expected}, got {actual}")


def _tensor(data: Any, name: str, shape: list[int | None], kind: str) -> Tensor:
    t = get_field(data, name)
    if t is None:
        _fail(name, "a tensor", "nothing (the field is missing)")
    if not isinstance(t, Tensor):
        _fail(name, "a torch.Tensor", type(t).__name__)
    want = "[" + ",".join("*" if s is None else str(s) for s in shape) + "]"
    if t.dim() != len(shape) or any(s is not None and g != s for g, s in zip(t.shape, shape)):
        _fail(name, f"shape {want}", f"shape {list(t.shape)}")
    if kind == "float" and not t.is_floating_point():
        _fail(name, "a floating-point tensor", t.dtype)
    if kind == "bool" and t.dtype != torch.bool:
        _fail(name, "a bool tensor", t.dtype)
    if kind == "int" and (t.is_floating_point() or t.dtype == torch.bool):
        _fail(name, "an integer tensor", t.dtype)
    return t


def read_inputs(data: Any, historical_steps: int, require_y: bool = False) -> dict[str, Tensor]:
    """Check and collect the fields the model reads. Returns a new dict of the caller's tensors
    (no copies; the model never writes into them). A missing map (no ``lane_vectors``) is read
    as zero lanes; a partial set of lane fields is an error."""
    T = historical_steps
    x = _tensor(data, "x", [None, T, 2], "float")
    N = x.shape[0]
    inp = {"x": x}
    inp["positions"] = _tensor(data, "positions", [N, None, 2], "float")
    inp["padding_mask"] = _tensor(data, "padding_mask", [N, None], "bool")
    for name in ("positions", "padding_mask"):
        if inp[name].shape[1] < T:
            _fail(name, f"at least {T} steps", f"shape {list(inp[name].shape)}")
    inp["bos_mask"] = _tensor(data, "bos_mask", [N, T], "bool")
    inp["rotate_angles"] = _tensor(data, "rotate_angles", [N], "float")
    inp["edge_index"] = _tensor(data, "edge_index", [2, None], "int").long()
    present = [n for n in LANE_FIELDS if get_field(data, n) is not None]
    if not present:
        inp.update(empty_lanes(x))
    else:
        missing = [n for n in LANE_FIELDS if n not in present]
        if missing:
            _fail(missing[0], "a tensor (lane fields come all together or not at all)",
                  f"nothing, while {present} are given")
        lv = _tensor(data, "lane_vectors", [None, 2], "float")
        L = lv.shape[0]
        inp["lane_vectors"] = lv
        for name in ("is_intersections", "turn_directions", "traffic_controls"):
            inp[name] = _tensor(data, name, [L], "int")
        inp["lane_actor_index"] = _tensor(data, "lane_actor_index", [2, None], "int").long()
        E = inp["lane_actor_index"].shape[1]
        inp["lane_actor_vectors"] = _tensor(data, "lane_actor_vectors", [E, 2], "float")
    y = get_field(data, "y")
    if y is not None or require_y:
        H = inp["padding_mask"].shape[1] - T
        inp["y"] = _tensor(data, "y", [N, H, 2], "float")
    _check_indices(inp, N)
    return inp


def empty_lanes(like: Tensor) -> dict[str, Tensor]:
    """The lane fields of a scene with no map (zero lanes, zero lane-agent edges)."""
    dev = like.device
    zeros_u8 = torch.zeros(0, dtype=torch.uint8, device=dev)
    return {"lane_vectors": like.new_zeros(0, 2), "is_intersections": zeros_u8,
            "turn_directions": zeros_u8.clone(), "traffic_controls": zeros_u8.clone(),
            "lane_actor_index": torch.zeros(2, 0, dtype=torch.long, device=dev),
            "lane_actor_vectors": like.new_zeros(0, 2)}


def _check_indices(inp: dict[str, Tensor], N: int) -> None:
    ei = inp["edge_index"]
    if ei.numel() and (int(ei.min()) < 0 or int(ei.max()) >= N):
        _fail("edge_index", f"agent indices in [0, {N})",
              f"range [{int(ei.min())}, {int(ei.max())}]")
    la = inp["lane_actor_index"]
    L = inp["lane_vectors"].shape[0]
    if la.numel():
        for row, size, what in ((0, L, "lane"), (1, N, "agent")):
            lo, hi = int(la[row].min()), int(la[row].max())
            if lo < 0 or hi >= size:
                _fail("lane_actor_index", f"{what} indices in row {row} within [0, {size})",
                      f"range [{lo}, {hi}]")
    for name, n in (("is_intersections", 2), ("turn_directions", 3), ("traffic_controls", 2)):
        v = inp[name]
        if v.numel() and (int(v.min()) < 0 or int(v.max()) >= n):
            _fail(name, f"values in [0, {n})", f"range [{int(v.min())}, {int(v.max())}]")
