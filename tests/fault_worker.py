"""Kill a write with SIGKILL at every one of its steps and check what a later load sees.

    python tests/fault_worker.py OUT_DIR [SEED]  ->  OUT_DIR/results.json

For each scenario (a proposal-cache build, a scene-store write with ``overwrite=True``, a head
save, a training run) the folder first holds the *old* content; a forked child writes the
*new* content and is killed at its ``k``-th step, for every ``k``: every rename, fsync, folder
swap and removal, and half-way through every file write (the child writes half the bytes, then
dies). The training run is also killed at random times. After each kill the parent loads the
folder and classifies what it sees: ``old``, ``new``, ``refused`` (an error naming the folder or
file), or ``mixed`` (anything else: a failure). A final uninterrupted write must then give
``new`` and leave no temporary folder behind.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np
import torch
from helpers import random_inputs

torch.set_num_threads(1)

import trnet.io.atomic
from trnet import TRNet, TRNetConfig
from trnet.data.scene import Scene
from trnet.data.store import load_scenes_dir, save_scenes
from trnet.errors import TrnetError
from trnet.io.cache import ProposalCache, write_cache
from trnet.training.loop import STATE_NAME, TrainConfig, fit, load_train_state


# --- killing at the k-th step -----------------------------------------------------------------
class Steps:
    """Counts the write steps of this process; at step ``kill_at`` it dies (SIGKILL)."""

    def __init__(self, kill_at: int) -> None:
        self.kill_at, self.n = kill_at, 0

    def step(self) -> bool:
        hit = self.n == self.kill_at
        self.n += 1
        return hit

    def install(self) -> None:
        def before(fn):  # type: ignore[no-untyped-def]
            def wrapped(*a, **kw):  # type: ignore[no-untyped-def]
                if self.step():
                    os.kill(os.getpid(), signal.SIGKILL)
                return fn(*a, **kw)
            return wrapped

        for name in ("replace", "rename", "fsync", "unlink"):
            setattr(os, name, before(getattr(os, name)))
        shutil.rmtree = before(shutil.rmtree)
        trnet.io.atomic._exchange = before(trnet.io.atomic._exchange)
        orig_bytes = Path.write_bytes

        def write_bytes(path, data):  # type: ignore[no-untyped-def]
            if self.step():  # half the bytes reach the disk, then the process dies
                orig_bytes(path, bytes(data)[: len(data) // 2])
                os.kill(os.getpid(), signal.SIGKILL)
            return orig_bytes(path, data)

        Path.write_bytes = write_bytes  # type: ignore[method-assign]
        orig_text = Path.write_text

        def write_text(path, text, *a, **kw):  # type: ignore[no-untyped-def]
            if self.step():
                orig_text(path, text[: len(text) // 2], *a, **kw)
                os.kill(os.getpid(), signal.SIGKILL)
            return orig_text(path, text, *a, **kw)

        Path.write_text = write_text  # type: ignore[method-assign]


def in_child(fn, kill_at: int, count_file: Path | None = None) -> str:  # type: ignore[no-untyped-def]
    """Run ``fn()`` in a forked child that dies at step ``kill_at``; 'killed' or 'finished'."""
    pid = os.fork()
    if pid == 0:
        steps = Steps(kill_at)
        steps.install()
        code = 0
        try:
            fn()
            if count_file is not None:
                count_file.write_text(str(steps.n))
        except BaseException:  # noqa: BLE001 - reported through the exit code
            code = 3
        os._exit(code)
    _, status = os.waitpid(pid, 0)
    if os.WIFSIGNALED(status):
        return "killed"
    return "finished" if os.WEXITSTATUS(status) == 0 else "error"


def count_steps(fn) -> int:  # type: ignore[no-untyped-def]
    f = Path(f"/tmp/.trnet-steps-{os.getpid()}")
    assert in_child(fn, -1, f) == "finished"
    n = int(f.read_text())
    f.unlink()
    return n


def classify(load, old, new) -> str:  # type: ignore[no-untyped-def]
    try:
        got = load()
    except (TrnetError, FileNotFoundError) as e:
        return f"refused: {type(e).__name__}"
    if got == old:
        return "old"
    if got == new:
        return "new"
    return "mixed"


def leftovers(target: Path) -> list[str]:
    return sorted(p.name for p in target.parent.glob(f".{target.name}.*"))


def sweep_kills(target: Path, make_old, write_new, load, old, new) -> dict:  # type: ignore[no-untyped-def]
    n = count_steps(lambda: (make_old(), write_new()))  # includes the old write's steps
    n_old = count_steps(make_old)
    outcomes = {}
    for k in range(n_old, n):
        shutil.rmtree(target.parent, ignore_errors=True)
        target.parent.mkdir(parents=True)
        make_old()
        status = in_child(write_new, k - n_old)
        outcomes[k - n_old] = (status, classify(load, old, new))
    write_new()  # a last, uninterrupted write recovers and cleans up
    final = classify(load, old, new)
    return {"steps": n - n_old, "outcomes": outcomes, "final": final,
            "leftovers": leftovers(target)}


# --- scenarios --------------------------------------------------------------------------------
def cache_batches(seed: int):  # type: ignore[no-untyped-def]
    out = []
    for k in range(3):
        p, s = random_inputs(B=2, N=3, M=2, F=4, D=4, L=6, seed=seed * 10 + k,
                             dtype=torch.float32)
        out.append((p, s, p.trajectories[:, :, 0], torch.ones(2, 3, 4, dtype=torch.bool),
                    [f"{seed}-{k}-{b}" for b in range(2)]))
    return out


def cache_content(directory: Path) -> list:
    c = ProposalCache(directory)
    return [{k: v.tolist() for k, v in c[i].items()} for i in range(len(c))]


def scenes(seed: int) -> list[Scene]:
    rng = np.random.default_rng(seed)
    return [Scene(scene_id=f"{seed}-{i}", positions=rng.normal(size=(2, 5, 2)).astype(np.float32),
                  headings=np.zeros((2, 5), np.float32), valid=np.ones((2, 5), bool),
                  agent_ids=["a", "b"], agent_types=["vehicle", "vehicle"],
                  target_indices=np.zeros(1, np.int64), current_index=2, dt=0.1,
                  map_polylines=[rng.normal(size=(3, 2)).astype(np.float32)],
                  map_types=np.zeros(1, np.int64), city=f"city{seed}")
            for i in range(4)]


def store_content(directory: Path) -> list:
    got, _ = load_scenes_dir(directory)
    return [(s.scene_id, s.city, s.positions.tolist(), [p.tolist() for p in s.map_polylines])
            for s in got]


def head(seed: int) -> TRNet:
    torch.manual_seed(seed)
    return TRNet(TRNetConfig(feature_dim=4, num_modes=2, horizon=4, d_model=8, num_heads=2,
                             tube_radius=10.0 + seed))


def head_content(directory: Path) -> tuple:
    m = TRNet.from_pretrained(directory)
    return (m.config.tube_radius, [v.tolist() for v in m.state_dict().values()])


def train_run(out: Path, stop: int | None = None) -> torch.nn.Module:
    torch.manual_seed(0)
    model = torch.nn.Linear(3, 2)
    xs = torch.randn(16, 3, generator=torch.Generator().manual_seed(0))

    def batches(epoch, rank, world):  # type: ignore[no-untyped-def]
        g = torch.Generator().manual_seed(epoch)
        order = torch.randperm(16, generator=g)
        return [xs[order[i:i + 4]] for i in range(0, 16, 4)]

    fit(model, lambda m, x: {"total": (m(x) - 1).pow(2).mean()}, batches, 4, out,
        TrainConfig(epochs=4, batch_size=4), progress=False, data_fingerprint="fp",
        stop_after_epochs=stop)
    return model


def state_epoch(out: Path, refs: dict[int, list]) -> str:
    """Which finished epoch the state on disk holds (it must equal that epoch's reference)."""
    path = out / STATE_NAME
    if not path.exists():
        return "absent"
    model = torch.nn.Linear(3, 2)
    opt = torch.optim.AdamW(model.parameters())
    try:
        meta = load_train_state(path, model, opt, None)
    except TrnetError as e:
        return f"refused: {type(e).__name__}"
    got = [v.tolist() for v in model.state_dict().values()]
    return f"epoch {meta['epoch']}" if refs.get(meta["epoch"]) == got else "mixed"


def run_train(root: Path, seed: int) -> dict:
    ref_dir = root / "t" / "ref"
    refs = {}
    for e in range(4):  # the reference state after each epoch
        shutil.rmtree(ref_dir, ignore_errors=True)
        train_run(ref_dir, stop=e + 1)
        m = torch.nn.Linear(3, 2)
        load_train_state(ref_dir / STATE_NAME, m, torch.optim.AdamW(m.parameters()), None)
        refs[e] = [v.tolist() for v in m.state_dict().values()]
    final = refs[3]
    out = root / "t" / "run"

    def one(kill) -> dict:  # type: ignore[no-untyped-def]
        shutil.rmtree(out, ignore_errors=True)
        status = kill()
        seen = state_epoch(out, refs)
        resumed = [v.tolist() for v in train_run(out).state_dict().values()]
        return {"status": status, "state": seen, "resumed_equals_uninterrupted":
                resumed == final}

    n = count_steps(lambda: train_run(out))
    outcomes = {k: one(lambda k=k: in_child(lambda: train_run(out), k)) for k in range(n)}
    rng = random.Random(seed)
    t_full = time.time()
    in_child(lambda: train_run(out), -1)
    t_full = time.time() - t_full
    timed = []
    for _ in range(4):
        delay = rng.uniform(0, t_full)

        def kill_after(delay=delay) -> str:  # type: ignore[no-untyped-def]
            pid = os.fork()
            if pid == 0:
                try:
                    train_run(out)
                finally:
                    os._exit(0)
            time.sleep(delay)
            os.kill(pid, signal.SIGKILL)
            _, status = os.waitpid(pid, 0)
            return "killed" if os.WIFSIGNALED(status) else "finished"

        timed.append({"delay_s": round(delay, 3), **one(kill_after)})
    return {"steps": n, "outcomes": outcomes, "timed": timed}


def main() -> None:
    root = Path(sys.argv[1])
    sys.stdout = open(os.devnull, "w")  # noqa: SIM115 - fit's per-epoch lines, until exit
    seed = int(sys.argv[2]) if len(sys.argv) > 2 else 0
    results = {}

    d = root / "c" / "cache"
    old_c, new_c = cache_batches(0), cache_batches(1)
    d.parent.mkdir(parents=True, exist_ok=True)
    write_cache(old_c, root / "c-old", scenes_per_shard=2)
    write_cache(new_c, root / "c-new", scenes_per_shard=2)
    results["cache"] = sweep_kills(
        d, lambda: write_cache(old_c, d, scenes_per_shard=2),
        lambda: write_cache(new_c, d, scenes_per_shard=2), lambda: cache_content(d),
        cache_content(root / "c-old"), cache_content(root / "c-new"))

    s = root / "s" / "store"
    old_s, new_s = scenes(0), scenes(1)
    save_scenes(old_s, root / "s-old", scenes_per_shard=2)
    save_scenes(new_s, root / "s-new", scenes_per_shard=2)
    results["store"] = sweep_kills(
        s, lambda: save_scenes(old_s, s, scenes_per_shard=2, overwrite=True),
        lambda: save_scenes(new_s, s, scenes_per_shard=2, overwrite=True),
        lambda: store_content(s), store_content(root / "s-old"), store_content(root / "s-new"))

    h = root / "h" / "head"
    old_h, new_h = head(0), head(1)
    old_h.save_pretrained(root / "h-old")
    new_h.save_pretrained(root / "h-new")
    results["head"] = sweep_kills(
        h, lambda: old_h.save_pretrained(h), lambda: new_h.save_pretrained(h),
        lambda: head_content(h), head_content(root / "h-old"), head_content(root / "h-new"))

    results["train"] = run_train(root, seed)
    (root / "results.json").write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
