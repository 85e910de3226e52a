"""Run under torchrun by tests/test_cuda.py: DDP steps of a TRNet head on a cache on CUDA
(``argv[3]``: the backend, nccl or gloo; ``argv[4]``: the device, ``cuda`` = cuda:LOCAL_RANK or
``cuda:0`` for two ranks sharing one GPU), then each rank writes its final weights."""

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
    cache_dir, out, backend, device = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3], sys.argv[4]
    rank, world, dev = init_distributed(device, backend=backend)
    assert world == 2 and dev.type == "cuda", (world, dev)
    cache = ProposalCache(cache_dir)
    hcfg = training_jobs.head_config_for(cache, d_model=16, num_heads=2)
    head = training_jobs.train_head(cache, out, hcfg, TrainConfig(epochs=2, batch_size=4, seed=3),
                                    progress=False, resume=False, device=dev)
    save_tensors(out / f"rank{rank}.safetensors", head.state_dict())
    dist.barrier()
    dist.destroy_process_group()
