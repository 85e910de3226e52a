"""``trnet bench --hivt``: HiVT-64 alone (the baseline) vs TwoStage(HiVT-64) on batches of 32
Argoverse-sized synthetic scenes (:func:`~trnet.bench.synthetic.av1_sized_scenes`), same run,
same threads, the sides taking turns (:func:`~trnet.bench.timing.best_of`). Both sides start
from the same trnet ``Batch`` and include building HiVT's inputs."""

from __future__ import annotations

import torch

from trnet.adapters.hivt.adapter import HiVTAdapter
from trnet.adapters.hivt.builder import build_from_batch
from trnet.adapters.hivt.model import HiVT
from trnet.bench.synthetic import av1_sized_scenes
from trnet.bench.timing import best_of, ratio


@torch.no_grad()
def run(batch_size: int = 32, repeat: int = 3, log=print) -> dict:  # type: ignore[no-untyped-def]
    from trnet.data.batch import collate
    from trnet.model.trnet import TRNet

    torch.manual_seed(0)
    hivt = HiVT().eval()
    two = TRNet.wrap(hivt).eval()
    batch = collate(av1_sized_scenes(batch_size), 20, 30)
    adapter = HiVTAdapter()
    t = best_of({
        "build": lambda: build_from_batch(batch),
        "hivt": lambda: hivt(build_from_batch(batch)),
        "adapter": lambda: adapter(hivt, batch),
        "two": lambda: two(batch),
    }, repeat)
    t_build, t_hivt, t_adapter, t_two = t["build"], t["hivt"], t["adapter"], t["two"]
    out = {"batch_size": batch_size, "threads": torch.get_num_threads(),
           "agents": int(batch.agent_mask.sum()), "build_s": t_build, "hivt_s": t_hivt,
           "adapter_s": t_adapter, "two_stage_s": t_two, "ratio": ratio(t_two, t_hivt),
           "hivt_ms_per_scene": t_hivt / batch_size * 1e3,
           "two_stage_ms_per_scene": t_two / batch_size * 1e3}
    log(f"  HiVT-64 alone (inputs built from the Batch): {t_hivt * 1e3:8.1f} ms per batch of "
        f"{batch_size} ({out['hivt_ms_per_scene']:.1f} ms/scene; building the inputs "
        f"{t_build * 1e3:.1f} ms)")
    log(f"  HiVT-64 + adapter (Proposals, hook):       {t_adapter * 1e3:8.1f} ms")
    log(f"  TwoStage(HiVT-64):                         {t_two * 1e3:8.1f} ms "
        f"({out['two_stage_ms_per_scene']:.1f} ms/scene); ratio {out['ratio']:.3f}x")
    return out
