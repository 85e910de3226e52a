"""The long HiVT-64 run's learning curve: training and validation loss, and minFDE6 on
the validation split and on 200 fitted sequences, per epoch.

    python examples/hivt/plot_curve.py examples/hivt/long_run/log.json docs/img/hivt-curve.png
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def main(log_path: str, out: str, floor: float | None = None) -> None:
    log = json.loads(Path(log_path).read_text())
    ep = [r["epoch"] + 1 for r in log]
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    a.plot(ep, [r["train_total"] for r in log], label="training loss (fitted 2,200, dropout on)")
    a.plot(ep, [r["val_loss"] for r in log], label="validation loss (200)")
    a.plot(ep, [r["fit200_loss"] for r in log], label="loss on 200 fitted sequences", ls="--")
    a.set_xlabel("epoch")
    a.set_ylabel("HiVT loss (Laplace NLL + CE)")
    a.legend()
    a.grid(alpha=0.3)
    b.plot(ep, [r["val_minFDE6"] for r in log], label="validation minFDE6 (200)")
    b.plot(ep, [r["fit200_minFDE6"] for r in log], label="minFDE6 on 200 fitted sequences",
           ls="--")
    if floor is not None:
        b.axhline(floor, color="grey", lw=1,
                  label=f"constant-velocity floor, validation ({floor:.2f})")
    b.set_yscale("log")
    b.set_xlabel("epoch")
    b.set_ylabel("minFDE6 (m), log scale")
    b.legend()
    b.grid(alpha=0.3, which="both")
    fig.suptitle("HiVT-64 port on 2,200 AV1 sequences, batch 8, one cosine over 64 epochs")
    fig.tight_layout()
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    print(f"wrote {out}")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], float(sys.argv[3]) if len(sys.argv) > 3 else None)
