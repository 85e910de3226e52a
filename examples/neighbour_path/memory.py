"""Peak memory of eager refinement when every tube holds the whole map (the slot counts are as
large as the input allows), with ``memory_budget_mb`` at several values.

    python examples/neighbour_path/memory.py [--points 20000] [--agents 200] [--budgets 256,1024]

One scene: ``--agents`` agents (all targets) within 10 m of the origin and ``--points`` map
points within 15 m, a default head (D=64, M=6, F=30, d=128, tube radius 20 m): every proposal's
tube is every point, so the eager slots hold ``P = L`` candidates per target (a [T,M,P,H]
attention of ``T*6*L*8`` entries if nothing were chunked). Each budget runs in a fresh process,
no gradient, one thread; prints the process's peak RSS (``ru_maxrss``) before and after the
forward pass and the chunk sizes the head chose.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

CHILD = r"""
import json, resource, sys, time, torch
from trnet import TRNet, TRNetConfig, Proposals, SceneContext
torch.set_num_threads(1)
N, L, budget = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3])
g = torch.Generator().manual_seed(0)
M, F = 6, 30
origins = (torch.rand(1, N, 2, generator=g) - 0.5) * 20
headings = torch.rand(1, N, generator=g) * 6.28
traj = origins[:, :, None, None] + torch.randn(1, N, M, F, 2, generator=g).cumsum(3) * 0.05
p = Proposals(traj, torch.softmax(torch.randn(1, N, M, generator=g), -1),
              torch.randn(1, N, M, 64, generator=g), origins, headings)
pts = (torch.rand(1, L, 2, generator=g) - 0.5) * 30
s = SceneContext(pts, torch.randint(0, 5, (1, L), generator=g), torch.ones(1, L, dtype=torch.bool))
torch.manual_seed(0)
head = TRNet(TRNetConfig(64, M, F, memory_budget_mb=budget)).eval()
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
sizes = []
real = type(head.stages[0]).forward
def spy(stage, *a, nb=None, **k):
    sizes.append([int(a[5].shape[0]), None if nb is None else list(nb.sizes())])
    return real(stage, *a, nb=nb, **k)
type(head.stages[0]).forward = spy
t0 = time.perf_counter()
with torch.no_grad():
    head(p, s)
print(json.dumps({"budget_mb": budget, "rss_before_mib": round(before),
                  "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024),
                  "wall_s": round(time.perf_counter() - t0, 1),
                  "search_chunk": head.target_chunk(N, L), "attention_chunks": sizes[:3],
                  "calls": len(sizes)}))
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--points", type=int, default=20_000)
    ap.add_argument("--agents", type=int, default=200)
    ap.add_argument("--budgets", default="256,1024")
    args = ap.parse_args()
    for b in args.budgets.split(","):
        proc = subprocess.run([sys.executable, "-c", CHILD, str(args.agents), str(args.points),
                               b], capture_output=True, text=True)
        if proc.returncode:
            raise RuntimeError(proc.stderr[-2000:])
        print(json.dumps(json.loads(proc.stdout.strip().splitlines()[-1])), flush=True)


if __name__ == "__main__":
    main()
