"""Exactness of the one neighbour path on real batches (docs/log/2026-12-18-neighbour-path.md).

    python examples/neighbour_path/compare.py batches --out DIR [--hivt-cache C] [--pgp-caches C,..]
    python examples/neighbour_path/compare.py run --batches DIR --out FILE [--oracle]
    python examples/neighbour_path/compare.py diff A B

``batches`` writes the real batches once as tensor files (outside the repository: they hold
data): AV1 sequences through the shipped HiVT-64 (a ``trnet cache`` of the held-out split),
nuScenes windows through the committed PGP (``trnet cache --adapter pgp`` of each ScenarioNet
folder) and the bundled demo's held-out scenes through its baseline. ``run`` refines every batch
with its head (the HiVT head on AV1, the PGP head on nuScenes, the demo head on the demo scenes),
with the batch's targets and with every agent as a target, and saves the outputs; ``--oracle``
runs the edge lists of ``tests/oracles.py`` instead. ``run`` uses whichever ``trnet`` is
importable, so the same command runs the code before the change::

    cd OLD_CHECKOUT && PYTHONPATH=. python NEW_CHECKOUT/examples/neighbour_path/compare.py run ...

``diff`` prints the largest absolute difference per head and output between two ``run`` files.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[2]
FIELDS = ("trajectories", "scores", "features", "origins", "headings", "agent_mask",
          "target_mask", "points", "point_types", "point_mask")
# which head refines which batches (folders as in the repository before and after the change)
HEADS = {"av1": "trnet/assets/hivt/trnet", "nuscenes": "examples/pgp/weights/trnet",
         "demo": "trnet/assets/demo/weights/trnet"}
# fields a head config may hold that today's TRNetConfig no longer has (behaviour always on)
RETIRED = {"encode_proposal", "relative_neighbours", "neighbour_samples", "attention",
           "head_type"}
# what a config without these fields meant when it was written (the old LEGACY_DEFAULTS)
LEGACY = {"identity_init": False, "score_head": "concat", "num_stages": 1,
          "stage_loss_weights": None}


def save_batch(path: Path, p, scene) -> None:
    torch.save({k: getattr(p if k in FIELDS[:7] else scene, k).detach().clone()
                for k in FIELDS}, path)


def batches(args: argparse.Namespace) -> None:
    from trnet.io.cache import ProposalCache

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cache = ProposalCache(args.hivt_cache)
    n = min(len(cache), args.av1_scenes)
    for i, b in enumerate(cache.batches(args.batch_size, range(n))):
        save_batch(out / f"av1-{i:02d}.pt", b.proposals, b.scene)
    k = 0
    for c in args.pgp_caches.split(","):
        for b in ProposalCache(c).batches(4):
            save_batch(out / f"nuscenes-{k:02d}.pt", b.proposals, b.scene)
            k += 1
    from trnet.adapters.baseline import load_first_stage
    from trnet.cli import demo

    _, held, _ = demo.demo_split(demo.ASSETS / "scenes")
    first = load_first_stage(demo.ASSETS / "weights" / "first_stage", max_agents=demo.MAX_AGENTS)
    with torch.no_grad():
        for i in range(0, min(len(held), args.demo_scenes), 4):
            p, scene = first.adapter(first.predictor, first.make_batch(held[i:i + 4]))
            save_batch(out / f"demo-{i // 4:02d}.pt", p, scene)
    print(json.dumps({"written": sorted(x.name for x in out.glob("*.pt"))}))


def load_head(directory: Path):  # type: ignore[no-untyped-def]
    """The head, through ``from_pretrained`` where this version reads the files, else from the
    raw files: the config without the retired fields (with the old defaults for the fields it
    predates) and the weights (the pre-cascade layout mapped to ``stages.0``)."""
    from trnet import TRNet, TRNetConfig

    try:
        return TRNet.from_pretrained(directory).eval()
    except Exception as e:  # noqa: BLE001 - a checkpoint format this version does not read
        print(f"{directory}: from_pretrained: {type(e).__name__}; reading the raw files",
              file=sys.stderr)
    from safetensors.torch import load_file

    d = json.loads((directory / "trnet_config.json").read_text())
    d = {**LEGACY, **{k: v for k, v in d.items() if k not in RETIRED}}
    model = TRNet(TRNetConfig(**d))
    state = load_file(str(directory / "trnet.safetensors"))
    if not any(k.startswith("stages.") for k in state):
        state = {"stages.0." + ("cls_head.net." + k[len("cls_head."):]
                                if k.startswith("cls_head.") and not k.startswith("cls_head.net.")
                                else k): v for k, v in state.items()}
    model.load_state_dict(state, strict=True)
    return model.eval()


def run(args: argparse.Namespace) -> None:
    from trnet import Proposals, SceneContext

    torch.set_num_threads(1)
    root = Path(args.heads_root)
    heads = {kind: load_head(root / rel) for kind, rel in HEADS.items()}
    if args.double:
        heads = {k: h.double() for k, h in heads.items()}
    if args.old_dense:  # the code before the change: its dense mode at the default caps
        for h in heads.values():
            h.config.attention = "dense"
    results: dict[str, torch.Tensor] = {}
    for f in sorted(Path(args.batches).glob("*.pt")):
        kind = f.name.split("-")[0]
        x = torch.load(f)
        if args.double:
            x = {k: v.double() if v.is_floating_point() else v for k, v in x.items()}
        p = Proposals(*(x[k] for k in FIELDS[:7]))
        scene = SceneContext(x["points"], x["point_types"], x["point_mask"])
        for who, tm in (("targets", p.target_mask), ("all", p.agent_mask)):
            q = Proposals(*(x[k] for k in FIELDS[:6]), tm)
            head = heads[kind]
            with torch.no_grad():
                if args.oracle:
                    sys.path.insert(0, str(REPO / "tests"))
                    from oracles import edge_lists

                    with edge_lists(head):
                        r = head(q, scene)
                else:
                    r = head(q, scene)
            key = f"{f.stem}/{who}"
            results[f"{key}/trajectories"] = r.trajectories
            results[f"{key}/scales"] = r.scales
            results[f"{key}/scores"] = r.scores
            results[f"{key}/logits"] = r.logits
            results[f"{key}/targets"] = tm.sum().reshape(1)
        print(f.name, flush=True)
    torch.save(results, args.out)


def diff(args: argparse.Namespace) -> None:
    a, b = torch.load(args.a), torch.load(args.b)
    assert a.keys() == b.keys(), sorted(set(a) ^ set(b))
    table: dict[str, dict[str, float]] = {}
    count: dict[str, dict[str, int]] = {}
    for k in sorted(a):
        batch, who, what = k.split("/")
        row = f"{batch.split('-')[0]}, {who}"
        if what == "targets":
            c = count.setdefault(row, {"batches": 0, "targets": 0})
            c["batches"] += 1
            c["targets"] += int(a[k])
            continue
        x, y = a[k], b[k]
        d = float((x.double() - y.double()).abs().max())
        table.setdefault(row, {})[what] = max(table.get(row, {}).get(what, 0.0), d)
        if what == "trajectories":  # entries over 1e-5 m, and the smallest coordinate there
            over = (x.double() - y.double()).abs() > 1e-5
            r = table[row]
            r["entries_over_1e-5"] = r.get("entries_over_1e-5", 0) + int(over.sum())
            if over.any():
                low = float(torch.maximum(x.abs(), y.abs())[over].min())
                r["smallest_coordinate_over"] = min(r.get("smallest_coordinate_over", 1e9), low)
    for row, r in table.items():
        print(f"{row:<18} {count[row]['batches']:>3} batches {count[row]['targets']:>6} targets  "
              + "  ".join(f"{w} {v:.3g}" for w, v in r.items()))
    print(json.dumps({"max": table, "counts": count}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("batches")
    b.add_argument("--out", required=True)
    b.add_argument("--hivt-cache", required=True)
    b.add_argument("--av1-scenes", type=int, default=128)
    b.add_argument("--batch-size", type=int, default=32)
    b.add_argument("--pgp-caches", required=True, help="comma-separated cache folders")
    b.add_argument("--demo-scenes", type=int, default=16)
    r = sub.add_parser("run")
    r.add_argument("--batches", required=True)
    r.add_argument("--out", required=True)
    r.add_argument("--heads-root", default=str(REPO),
                   help="where HEADS' folders are (the checkout being compared)")
    r.add_argument("--oracle", action="store_true", help="the edge lists of tests/oracles.py")
    r.add_argument("--double", action="store_true", help="heads and batches in float64")
    r.add_argument("--old-dense", action="store_true",
                   help="(the code before the change only) its attention='dense' mode")
    d = sub.add_parser("diff")
    d.add_argument("a")
    d.add_argument("b")
    args = ap.parse_args()
    {"batches": batches, "run": run, "diff": diff}[args.cmd](args)


if __name__ == "__main__":
    main()
