"""Run under torchrun by tests/test_train.py: a few DDP steps of a TRNet head on a cache, then
each rank writes its final weights."""

import sys
from pathlib import Path

import torch
import torch.distributed as dist

from trnet.io.cache import ProposalCache
from trnet.io.checkpoint import save_tensors
from trnet.training import jobs as training_jobs
from trnet.training.loop import TrainConfig, init_distributed

if __name__ == "__main__":
    torch.set_num_threads(1)
    cache_dir, out = Path(sys.argv[1]), Path(sys.argv[2])
    rank, world, _ = init_distributed()
    assert world == 2, world
    cache = ProposalCache(cache_dir)
    hcfg = training_jobs.head_config_for(cache, d_model=16, num_heads=2)
    head = training_jobs.train_head(cache, out, hcfg, TrainConfig(epochs=2, batch_size=4, seed=3),
                           progress=False, resume=False)
    save_tensors(out / f"rank{rank}.safetensors", head.state_dict())
    dist.barrier()
    dist.destroy_process_group()
