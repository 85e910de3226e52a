"""The largest difference between the slots and the edge-list oracle, outputs and gradients, on
the crowded float64 scenes of tests/test_dense.py (tubes of 270-290 points, groups of 54-66).

    python examples/neighbour_path/synthetic.py
"""

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tests"))
torch.set_num_threads(1)
from oracles import edge_lists  # noqa: E402
from test_dense import crowded, head, largest, outputs_and_grads  # noqa: E402

worst_y = worst_g = 0.0
sizes = []
for seed in range(8):
    for kw in (dict(), dict(max_tube_points=7), dict(num_stages=2, tube_radius=[8.0, 5.0]),
               dict(score_head="per_mode", tube_edge_features=False)):
        p, s = crowded(seed)
        sizes.append(largest(p, s, 8.0, 6.0))
        m = head(p, seed=seed, dropout=0.0, **kw).train()
        fut = p.trajectories[:, :, 0] + 0.4
        (ya, ga) = outputs_and_grads(m, p, s, fut)
        with edge_lists(m):
            (yb, gb) = outputs_and_grads(m, p, s, fut)
        worst_y = max(worst_y, max(float((a - b).abs().max()) for a, b in zip(ya, yb)))
        for k in ga.keys() | gb.keys():
            a, b = ga.get(k), gb.get(k)
            a = torch.zeros_like(b) if a is None else a
            b = torch.zeros_like(a) if b is None else b
            worst_g = max(worst_g, float((a - b).abs().max()))
print({"configs": len(sizes), "tube sizes": (min(t for t, _ in sizes), max(t for t, _ in sizes)),
       "group sizes": (min(g for _, g in sizes), max(g for _, g in sizes)),
       "max output diff": worst_y, "max gradient diff": worst_g})
