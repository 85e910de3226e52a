"""trnet.data: scene records, readers, windowing and batching.

* :class:`Scene` / :class:`Batch` / :class:`SkipReport` — the records (:mod:`trnet.data.scene`).
* :func:`cut_window`, :func:`collate`, :func:`ground_truth` — windows and batches
  (:mod:`trnet.data.batch`).
* :func:`load_scenes`, :func:`split_scenes` — sources by spec (``av1:DIR``, ``scenarionet:DIR``,
  ``av2:DIR``, ``sim:DIR``, ``scenes:DIR``; :mod:`trnet.data.sources`).
* :func:`save_scenes`, :func:`load_scenes_dir` — the safetensors dataset format
  (:mod:`trnet.data.store`).
* Readers: :mod:`trnet.data.av1`, :mod:`trnet.data.navmap`, :mod:`trnet.data.scenarionet`.
"""

from trnet.data.batch import collate, cut_window, ground_truth, headings_from_positions
from trnet.data.scene import AGENT_TYPES, Batch, Scene, SkipReport
from trnet.data.sources import load_scenes, parse_spec, split_scenes
from trnet.data.store import load_scenes_dir, save_scenes

__all__ = [
    "AGENT_TYPES",
    "Batch",
    "Scene",
    "SkipReport",
    "collate",
    "cut_window",
    "ground_truth",
    "headings_from_positions",
    "load_scenes",
    "load_scenes_dir",
    "parse_spec",
    "save_scenes",
    "split_scenes",
]
