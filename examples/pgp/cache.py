"""Cache the committed PGP first stage's proposals on run.py's windows, for head ablations.

    python examples/pgp/cache.py --work runs/pgp-cache [--weights examples/pgp/weights]

Reads the same ScenarioNet nuScenes windows as ``run.py`` (2 Hz, split by scene, training
windows at ``--cache-stride``, held-out ones at ``--heldout-stride``) and writes
``WORK/cache_train`` and ``WORK/cache_heldout`` through the committed first stage, loaded as
``trnet eval --adapter pgp`` loads it. Then, for example (the head-options table)::

    python examples/heads/run.py --cache runs/pgp-cache/cache_train \\
        --held-cache runs/pgp-cache/cache_heldout --train 1000 --work runs/heads-pgp \\
        --convention nuscenes --k 10 --k 5 --head-option max_tube_points=64
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from trnet.adapter import load_first_stage
from trnet.training import jobs as training_jobs

sys.path.insert(0, str(Path(__file__).resolve().parent))
from run import DATA, FUTURE, PAST, RATE_HZ, WEIGHTS, cap, every, read_nuscenes, split_by_scene


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(DATA), help="folder of ScenarioNet pickles")
    ap.add_argument("--weights", default=str(WEIGHTS), help="the committed PGP weights folder")
    ap.add_argument("--work", required=True, help="where the two caches go")
    ap.add_argument("--train-fraction", type=float, default=0.8)
    ap.add_argument("--cache-stride", type=int, default=2)
    ap.add_argument("--heldout-stride", type=int, default=2)
    ap.add_argument("--max-windows", type=int, default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    work = Path(args.work)
    windows, skips = read_nuscenes(args.data, None, PAST, FUTURE, rate_hz=RATE_HZ, stride=1)
    train_all, held_all = split_by_scene(windows, args.train_fraction)
    parts = {"cache_train": cap(every(train_all, args.cache_stride), args.max_windows),
             "cache_heldout": cap(every(held_all, args.heldout_stride), args.max_windows)}
    first = load_first_stage("pgp", Path(args.weights) / "first_stage")
    for name, part in parts.items():
        if not (work / name / "index.json").is_file():
            training_jobs.build_cache(first, part, work / name, batch_size=8,
                             meta={"split": name.split("_")[1]})
    summary = {name: {"windows": len(p), "targets": sum(len(w.target_indices) for w in p)}
               for name, p in parts.items()}
    print(json.dumps({**summary, "skips": skips}))


if __name__ == "__main__":
    main()
