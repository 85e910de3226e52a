"""``trnet bench --latency``: p50/p99 latency of one head at batch 1, one CPU thread, in every
way it can run.

Scenes are synthetic but shaped like real ones (:func:`road_scene`): map points along a grid of
roads, agents on the roads heading along them, modes that fan out. Sizes: AV1 (40 agents, 3,000
points) with 1 target and with all 40, and a dense urban scene (200 agents, 20,000 points, all
targets). Runners, one table: eager (the slot counts from the scene), ``torch.compile`` of the
exported module (plain, and with inductor's ``freezing`` and ``cpp_wrapper``: the deployment
settings), the exported program (``.pt2``, run by PyTorch op by op, and compiled ahead of time
by AOTInductor, as C++ runs it) and onnxruntime; the graph runners run the default exported graph
(:class:`trnet.deploy.export.DeployableHead`: the targets by index, so one target costs one
target). Wall-clock percentiles (:func:`trnet.bench.timing.percentiles`) are the headline, with
each runner's p50 over eager mode's (the baseline, measured in the same run); the median CPU
time of the thread is printed beside them, since on a loaded machine wall time also counts the
time the thread waited for a core.
"""

from __future__ import annotations

import math
import tempfile
from collections.abc import Callable
from pathlib import Path

import torch

from trnet.bench.timing import Stopwatch, percentiles, ratio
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


def run(repeat: int = 50, urban_repeat: int = 10, preset: str = "av1", compile: bool = True,
        log=print) -> dict:
    """The latency table (see the module docstring); returns it as a dict."""
    from trnet.bench.neighbours import neighbour_sizes, summarise
    from trnet.config import TRNetConfig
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
    from trnet.model.trnet import TRNet

    torch.set_num_threads(1)
    torch.manual_seed(0)
    head = TRNet(TRNetConfig(feature_dim=64, num_modes=6, horizon=30)).eval()
    with torch.no_grad():  # move away from the identity, so that the diff column means something
        g = torch.Generator().manual_seed(0)
        for q in head.parameters():
            q.add_(torch.randn(q.shape, generator=g) * 0.02)
    caps = PRESETS[preset]
    module = DeployableHead(head, **caps)
    out: dict = {"threads": 1, "torch": torch.__version__, "caps": caps, "scenes": {}}
    with tempfile.TemporaryDirectory() as tmp:
        with Stopwatch() as w:
            program_path = export_program(module, Path(tmp) / "head.pt2")
            program = load_program(program_path)
        out["export_program_s"] = w.seconds
        aot: Callable | str = "not run (--no-compile)"
        if compile:
            try:
                with Stopwatch() as w:
                    aot = load_compiled(compile_program(program_path,
                                                        Path(tmp) / "head_aot.pt2"))
                out["compile_program_s"] = w.seconds
            except Exception as e:  # noqa: BLE001 - no C++ compiler, say why
                aot = f"not run: {type(e).__name__}: {str(e)[:200]}"
        try:
            with Stopwatch() as w:
                onnx = OnnxHead(export_onnx(module, Path(tmp) / "head.onnx"), threads=1)
            out["export_onnx_s"] = w.seconds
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
        sizes = summarise(neighbour_sizes(head.config, p, s, all_agents=True),
                          {"tube": [caps["tube_k"]], "group": [caps["group_k"]],
                           "candidates": [caps["tube_candidates"]]})
        rows: dict = {"sizes": sizes}
        reps = urban_repeat if N > 100 else repeat
        with torch.no_grad():
            want = head(p, s).trajectories[torch.arange(p.batch_size)[:, None], x[6]]
            runners: dict[str, Callable | str] = {"eager": lambda p=p, s=s: head(p, s)}
            runners.update({mode: fn if isinstance(fn, str) else (lambda f=fn, x=x: f(*x))
                            for mode, fn in graph.items()})
            for mode, call in runners.items():
                if isinstance(call, str):
                    rows[mode] = {"skipped": call}
                    continue
                try:
                    with Stopwatch() as w:
                        first = call()
                    rows[mode] = {"first_call_s": w.seconds}
                    got = first[0] if isinstance(first, (tuple, list)) else first.trajectories
                    if mode != "eager":  # the reference (exact); the graphs' caps may cut
                        rows[mode]["max_diff_vs_eager"] = float((got - want).abs().max())
                    rows[mode].update(percentiles(call, reps))
                except Exception as e:  # noqa: BLE001 - report why a runner could not run
                    rows[mode] = {"skipped": f"{type(e).__name__}: {str(e)[:200]}"}
                    if mode in ("torch.compile", "compile, frozen"):  # do not recompile
                        graph[mode] = rows[mode]["skipped"]
        base = rows["eager"].get("p50_ms")  # the baseline of every row's ratio
        for mode, r in rows.items():
            if mode != "sizes" and "p50_ms" in r and base is not None:
                r["p50_vs_eager"] = ratio(r["p50_ms"], base)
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
                         f"{r['first_call_s']:6.2f} s)"
                         + (f"  {r['p50_vs_eager']:.2f}x eager"
                            if "p50_vs_eager" in r else ""))
    return "\n".join(lines)


def _q(s: dict) -> str:
    q = s["quantiles"]
    return f"{q['0.5']:.0f}/{q['0.99']:.0f}/{q['1.0']:.0f}"
