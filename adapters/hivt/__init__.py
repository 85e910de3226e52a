"""HiVT for trnet: a pure-PyTorch port that loads official weights, an input builder and the
adapter.

* :class:`HiVT` / :class:`HiVTConfig`: the port (no torch_geometric, no Lightning).
* :func:`load_official_checkpoint`, :func:`save_safetensors`, :func:`load_safetensors`.
* :func:`hivt_loss`: HiVT's own training loss.
"""

from trnet.adapters.hivt.model import HiVT, HiVTConfig

__all__ = ["HiVT", "HiVTConfig"]
