"""``trnet bench --latency``: p50/p99 latency of one head at batch 1, one CPU thread, in every
way it can run (issue 15 §3).

Scenes are synthetic but shaped like real ones (:func:`road_scene`): map points along a grid of
roads, agents on the roads heading along them, modes that fan out. Sizes: AV1 (40 agents, 3,000
points) with 1 target and with all 40, and a dense urban scene (200 agents, 20,000 points, all
targets). Runners, one table: eager edge lists, eager dense, ``torch.compile`` of the dense head
(plain, and with inductor's ``freezing`` and ``cpp_wrapper``: the deployment settings), the
exported program (``.pt2``, run by PyTorch op by op, and compiled ahead of time by AOTInductor,
as C++ runs it) and onnxruntime; the graph runners run the default exported graph
(:class:`trnet.export.DeployableHead`: the targets by index, so one target costs one target).
Wall-clock percentiles are the headline; the
median CPU time of the thread is printed beside them, since on a loaded machine wall time also
counts the time the thread waited for a core.
"""

from __future__ import annotations

import dataclasses
import math
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import torch

from trnet.types import Proposals, SceneContext

# (name, agents, points, targets, metres between map points)
SCENES = (("av1, 1 target", 40, 3_000, 1, 3.0), ("av1, 40 targets", 40, 3_000, 40, 3.0),
          ("urban, 200 targets", 200, 20_000, 200, 1.5))


def road_scene(N: int, L: int, M: int = 6, F: int = 30, D: int = 64, targets: int | None = None,
               spacing: float = 1.5, block: float = 40.0, seed: int = 0
               ) -> tuple[Proposals, SceneContext]:
    """One scene: ``L`` map points every ``spacing`` m along a square grid of roads ``block`` m
    apart (the grid as large as ``L`` needs), ``N`` agents on the roads of the central part, at
    0-15 m/s along their road, ``M`` modes fanning out by up to 15 degrees per second; the first
    ``targets`` agents (default all) are targets."""
    g = torch.Generator().manual_seed(seed)
    extent = math.sqrt(L * spacing * block / 2)  # total road length 2 * extent^2 / block
    lines = max(1, int(extent // block))
    along = torch.rand(L, generator=g) * extent
    road = torch.randint(0, lines, (L,), generator=g).float() * block
    vertical = torch.rand(L, generator=g) < 0.5
    pts = torch.where(vertical[:, None], torch.stack([road, along], -1),
                      torch.stack([along, road], -1))
    # agents: on a road near the centre, heading along it (either way)
    lo = int(lines * 0.3)
    a_road = torch.randint(lo, max(lo + 1, int(lines * 0.7)), (N,), generator=g).float() * block
    a_along = extent * (0.3 + 0.4 * torch.rand(N, generator=g))
    a_vert = torch.rand(N, generator=g) < 0.5
    origins = torch.where(a_vert[:, None], torch.stack([a_road, a_along], -1),
                          torch.stack([a_along, a_road], -1))
    flip = (torch.rand(N, generator=g) < 0.5).float() * math.pi
    headings = torch.where(a_vert, math.pi / 2, 0.0) + flip
    speed = torch.rand(N, 1, 1, generator=g) * 1.5  # metres per 0.1 s step
    turn = (torch.rand(N, M, 1, generator=g) - 0.5) * math.radians(15) * 0.1 * 2
    t = torch.arange(1, F + 1).float()
    ang = headings[:, None, None] + turn * t
    traj = origins[:, None, None] + (torch.stack([ang.cos(), ang.sin()], -1)
                                     * speed[..., None]).cumsum(2)
    scores = torch.softmax(torch.randn(N, M, generator=g), -1)
    tm = torch.zeros(N, dtype=torch.bool)
    tm[: N if targets is None else targets] = True
    p = Proposals(traj[None], scores[None], torch.randn(1, N, M, D, generator=g),
                  origins[None], headings[None], target_mask=tm[None])
    scene = SceneContext(pts[None], torch.randint(0, 5, (1, L), generator=g),
                         torch.ones(1, L, dtype=torch.bool))
    return p, scene


def percentiles(fn: Callable[[], object], repeat: int, warmup: int = 2) -> dict:
    """Wall-clock p50/p99 (ms) over ``repeat`` calls, and the median thread CPU time."""
    for _ in range(warmup):
        fn()
    wall, cpu = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.thread_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
    wall_t, cpu_t = torch.tensor(wall) * 1e3, torch.tensor(cpu) * 1e3
    return {"p50_ms": float(wall_t.quantile(0.5)), "p99_ms": float(wall_t.quantile(0.99)),
            "cpu_p50_ms": float(cpu_t.quantile(0.5)), "repeat": repeat}


def run(repeat: int = 50, urban_repeat: int = 10, preset: str = "av1", compile: bool = True,
        log=print) -> dict:
    """The latency table (see the module docstring); returns it as a dict."""
    from trnet import TRNet, TRNetConfig
    from trnet.bench.neighbours import neighbour_sizes, summarise
    from trnet.deploy.export import (
        PRESETS,
        DeployableHead,
        OnnxHead,
        compile_program,
        export_onnx,
        export_program,
        graph_inputs,
        load_compiled,
        load_program,
    )

    torch.set_num_threads(1)
    torch.manual_seed(0)
    edges = TRNet(TRNetConfig(feature_dim=64, num_modes=6, horizon=30)).eval()
    with torch.no_grad():  # move away from the identity, so that the diff column means something
        g = torch.Generator().manual_seed(0)
        for q in edges.parameters():
            q.add_(torch.randn(q.shape, generator=g) * 0.02)
    caps = PRESETS[preset]
    dense = TRNet(dataclasses.replace(edges.config, attention="dense", **caps)).eval()
    dense.load_state_dict(edges.state_dict())
    module = DeployableHead(edges, **caps)
    out: dict = {"threads": 1, "torch": torch.__version__, "caps": caps, "scenes": {}}
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        program_path = export_program(module, Path(tmp) / "head.pt2")
        program = load_program(program_path)
        out["export_program_s"] = time.perf_counter() - t0
        aot: Callable | str = "not run (--no-compile)"
        if compile:
            try:
                t0 = time.perf_counter()
                aot = load_compiled(compile_program(program_path, Path(tmp) / "head_aot.pt2"))
                out["compile_program_s"] = time.perf_counter() - t0
            except Exception as e:  # noqa: BLE001 - no C++ compiler, say why
                aot = f"not run: {type(e).__name__}: {str(e)[:200]}"
        try:
            t0 = time.perf_counter()
            onnx = OnnxHead(export_onnx(module, Path(tmp) / "head.onnx"), threads=1)
            out["export_onnx_s"] = time.perf_counter() - t0
        except ImportError as e:
            onnx = f"not run: {e}"
    # the runners that take the graph's inputs; a string says why one does not run
    graph: dict[str, Callable | str] = {"torch.compile": "not run (--no-compile)",
                                        "compile, frozen": "not run (--no-compile)"}
    if compile:
        graph["torch.compile"] = torch.compile(module, fullgraph=True, dynamic=False)
        # the deployment settings: weights frozen into the graph (prepacked for the CPU's GEMM),
        # and a C++ wrapper instead of Python between the kernels
        graph["compile, frozen"] = torch.compile(module, fullgraph=True, dynamic=False,
                                                 options={"freezing": True, "cpp_wrapper": True})
    graph.update({"exported program": program, "program, AOTInductor": aot, "onnxruntime": onnx})
    for name, N, L, T, spacing in SCENES:
        p, s = road_scene(N, L, targets=T, spacing=spacing)
        x = graph_inputs(p, s)
        sizes = summarise(neighbour_sizes(edges.config, p, s, all_agents=True),
                          {"tube": [caps["tube_k"]], "group": [caps["group_k"]],
                           "candidates": [caps["tube_candidates"]]})
        rows: dict = {"sizes": sizes}
        reps = urban_repeat if N > 100 else repeat
        with torch.no_grad():
            want = dense(p, s).trajectories[torch.arange(p.batch_size)[:, None], x[6]]
            runners: dict[str, Callable | str] = {
                "eager edges": lambda p=p, s=s: edges(p, s),
                "eager dense": lambda p=p, s=s: dense(p, s)}
            runners.update({mode: fn if isinstance(fn, str) else (lambda f=fn, x=x: f(*x))
                            for mode, fn in graph.items()})
            for mode, call in runners.items():
                if isinstance(call, str):
                    rows[mode] = {"skipped": call}
                    continue
                try:
                    t0 = time.perf_counter()
                    first = call()
                    rows[mode] = {"first_call_s": time.perf_counter() - t0}
                    got = first[0] if isinstance(first, (tuple, list)) else first.trajectories
                    if mode not in ("eager edges", "eager dense"):  # dense: the reference
                        rows[mode]["max_diff_vs_eager_dense"] = float((got - want).abs().max())
                    rows[mode].update(percentiles(call, reps))
                except Exception as e:  # noqa: BLE001 - report why a runner could not run
                    rows[mode] = {"skipped": f"{type(e).__name__}: {str(e)[:200]}"}
                    if mode in ("torch.compile", "compile, frozen"):  # do not recompile
                        graph[mode] = rows[mode]["skipped"]
        out["scenes"][name] = rows
        log(format_rows(name, rows))
    return out


def format_rows(name: str, rows: dict) -> str:
    lines = [f"  {name}: tube p50/p99/max {_q(rows['sizes']['tube'])}, group "
             f"{_q(rows['sizes']['group'])}, candidates {_q(rows['sizes']['candidates'])}"]
    for mode, r in rows.items():
        if mode == "sizes":
            continue
        if "skipped" in r:
            lines.append(f"    {mode:<20} skipped: {r['skipped']}")
        else:
            lines.append(f"    {mode:<20} p50 {r['p50_ms']:8.2f} ms  p99 {r['p99_ms']:8.2f} ms  "
                         f"(cpu p50 {r['cpu_p50_ms']:8.2f} ms; first call "
                         f"{r['first_call_s']:6.2f} s)")
    return "\n".join(lines)


def _q(s: dict) -> str:
    q = s["quantiles"]
    return f"{q['0.5']:.0f}/{q['0.99']:.0f}/{q['1.0']:.0f}"
