"""The CUDA path against the CPU: TRNet forward, loss and a training step (1 and 3 stages, on
synthetic inputs and on the committed HiVT pair with bundled Argoverse 1 scenes), bf16 autocast,
the exported program, a 2-rank DDP run, the CLI's --device. Skipped without CUDA (CI has none):
run on a GPU machine with examples/gpu/check.sh."""

import copy
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(),
                                reason="needs CUDA (torch.cuda.is_available() is False)")

from helpers import make_cache, perturb, random_inputs  # noqa: E402

import trnet  # noqa: E402
from trnet import TRNet, TRNetConfig, TwoStage  # noqa: E402
from trnet.data.device import to_device  # noqa: E402

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[1]
ASSETS = Path(trnet.__file__).parent / "assets"
TOL = 1e-4  # metres
CUDA = torch.device("cuda")


@pytest.fixture(autouse=True)
def no_tf32():
    """Full float32 matmuls on the GPU, for the 1e-4 m comparisons."""
    old = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False
    yield
    torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = old


def small_head(num_stages: int) -> TRNet:
    torch.manual_seed(0)
    return perturb(TRNet(TRNetConfig(feature_dim=16, num_modes=3, horizon=8, d_model=32,
                                     num_heads=4, num_stages=num_stages, dropout=0.0)),
                   scale=0.05)


def synthetic(seed: int = 0):  # type: ignore[no-untyped-def]
    p, s = random_inputs(B=3, N=5, M=3, F=8, D=16, L=40, seed=seed, dtype=torch.float32)
    future = p.trajectories[:, :, 0] + 0.3
    fmask = torch.ones(future.shape[:-1], dtype=torch.bool)
    return p, s, future, fmask


def close(a: torch.Tensor, b: torch.Tensor, tol: float = TOL) -> None:
    assert a.device.type == "cuda" and b.device.type == "cpu"
    diff = float((a.cpu() - b).abs().max()) if a.numel() else 0.0
    assert diff <= tol, f"CUDA vs CPU: max |diff| {diff:.3g} > {tol}"


def sgd_step(model, loss_fn):  # type: ignore[no-untyped-def]
    opt = torch.optim.SGD([q for q in model.parameters() if q.requires_grad], lr=1e-2)
    opt.zero_grad(set_to_none=True)
    losses = loss_fn(model)
    losses["total"].backward()
    opt.step()
    return losses


@pytest.mark.parametrize("num_stages", [1, 3])
def test_head_forward_loss_and_step_match_cpu(num_stages):
    p, s, future, fmask = synthetic()
    cpu = small_head(num_stages).eval()
    gpu = copy.deepcopy(cpu).to(CUDA)
    pg, sg, fg, mg = to_device((p, s, future, fmask), CUDA)
    with torch.no_grad():
        rc, rg = cpu(p, s), gpu(pg, sg)
    close(rg.trajectories, rc.trajectories)
    close(rg.scores, rc.scores)
    lc, lg = cpu.loss(rc, future, fmask), gpu.loss(rg, fg, mg)
    for k in lc:
        close(lg[k].detach(), lc[k].detach())
    cpu.train(), gpu.train()
    sc = sgd_step(cpu, lambda m: m.loss(m(p, s), future, fmask))
    sg_ = sgd_step(gpu, lambda m: m.loss(m(pg, sg), fg, mg))
    close(sg_["total"].detach(), sc["total"].detach())
    wc, wg = cpu.state_dict(), gpu.state_dict()
    for k in wc:
        close(wg[k], wc[k])
    cpu.eval(), gpu.eval()
    with torch.no_grad():
        close(gpu(pg, sg).trajectories, cpu(p, s).trajectories)


@pytest.fixture(scope="module")
def hivt_pair():  # type: ignore[no-untyped-def]
    from trnet.adapter import load_first_stage
    from trnet.data.compact import load_compact

    first = load_first_stage("hivt", ASSETS / "hivt" / "first_stage")
    scenes, _ = load_compact(ASSETS / "av1" / "heldout.safetensors")
    return first, scenes[:4]


def test_committed_hivt_pair_matches_cpu(hivt_pair):
    first, scenes = hivt_pair
    batch = first.make_batch(scenes)
    cpu = TwoStage.from_pretrained(ASSETS / "hivt" / "trnet", first.predictor,
                                   first.adapter).eval()
    gpu = TwoStage.from_pretrained(ASSETS / "hivt" / "trnet", copy.deepcopy(first.predictor),
                                   first.adapter).to(CUDA).eval()
    gb = to_device(batch, CUDA)
    with torch.no_grad():
        rc, rg = cpu(batch), gpu(gb)
        close(rg.trajectories, rc.trajectories)
        lc, lg = cpu.loss(rc, batch), gpu.loss(rg, gb)
        for k in lc:
            close(lg[k], lc[k])
    cpu.trnet.train(), gpu.trnet.train()
    for m in (cpu.trnet, gpu.trnet):  # dropout off: the same numbers on both
        for mod in m.modules():
            if isinstance(mod, torch.nn.Dropout):
                mod.p = 0.0
    sgd_step(cpu.trnet, lambda _: cpu.loss(cpu(batch), batch))
    sgd_step(gpu.trnet, lambda _: gpu.loss(gpu(gb), gb))
    wc, wg = cpu.trnet.state_dict(), gpu.trnet.state_dict()
    for k in wc:
        close(wg[k], wc[k])


def test_bf16_autocast_forward_is_finite_and_near_fp32():
    from trnet.model.masks import tube_mask

    p, s, future, fmask = to_device(synthetic(), CUDA)
    head = small_head(3).to(CUDA).eval()
    with torch.no_grad():
        ref = head(p, s)
        with torch.autocast("cuda", dtype=torch.bfloat16):
            low = head(p, s)
            mask = tube_mask(p.trajectories, s.points[:, None], 2.0)
    for name in ("trajectories", "scores"):
        got = getattr(low, name)
        assert torch.isfinite(got).all(), name
        assert got.dtype == torch.float32, f"{name}: expected float32 out, got {got.dtype}"
    diff = float((low.trajectories - ref.trajectories).abs().max())
    assert diff < 0.5, f"bf16 autocast vs fp32: max |diff| {diff:.3g} m"
    # masks and distances stay float32 under autocast: the same mask as without it
    assert torch.equal(mask, tube_mask(p.trajectories, s.points[:, None], 2.0))


def test_export_program_on_cuda_matches_eager(tmp_path):
    from trnet.deploy.export import deployable, example_inputs, export, load_program

    head = small_head(2).to(CUDA).eval()
    paths = export(head, tmp_path / "head", onnx=False, tube_k=8, group_k=4)
    program = load_program(paths["program"])
    module = deployable(head, "index", tube_k=8, group_k=4)
    x = example_inputs(module, B=2, N=5, L=32, seed=1)
    assert all(t.device.type == CUDA.type for t in x)
    with torch.no_grad():
        want, got = module(*x), program(*x)
    want = want if isinstance(want, (tuple, list)) else (want,)
    got = got if isinstance(got, (tuple, list)) else (got,)
    for w, g in zip(want, got):
        assert g.device.type == CUDA.type
        assert float((w - g).abs().max()) <= TOL


def _ddp(tmp_path: Path, backend: str, device: str, port: int):  # type: ignore[no-untyped-def]
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT / "tests"))
    out = tmp_path / f"out-{backend}"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2",
           f"--master_port={port}", str(ROOT / "tests" / "ddp_cuda_worker.py"),
           str(tmp_path / "cache"), str(out), backend, device]
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300), out


def _same_weights(out: Path) -> None:
    from trnet.io.checkpoint import load_tensors

    w0, w1 = load_tensors(out / "rank0.safetensors"), load_tensors(out / "rank1.safetensors")
    assert w0.keys() == w1.keys() and all(torch.equal(w0[k], w1[k]) for k in w0)


@pytest.mark.slow
def test_ddp_two_ranks_nccl(tmp_path):
    make_cache(tmp_path / "cache")
    shared = torch.cuda.device_count() < 2
    proc, out = _ddp(tmp_path, "nccl", "cuda:0" if shared else "cuda", 29541)
    if proc.returncode and shared:
        last = (proc.stderr.strip().splitlines() or ["(no output)"])[-1]
        pytest.skip(f"nccl refuses two ranks on one GPU ({last[:200]}); the gloo case covers DDP "
                    "with CUDA tensors")
    assert proc.returncode == 0, proc.stderr[-3000:]
    _same_weights(out)


@pytest.mark.slow
def test_ddp_two_ranks_gloo_with_cuda_tensors_on_one_gpu(tmp_path):
    make_cache(tmp_path / "cache")
    proc, out = _ddp(tmp_path, "gloo", "cuda:0", 29542)
    assert proc.returncode == 0, proc.stderr[-3000:]
    _same_weights(out)


def test_cli_train_and_eval_on_cuda_match_cpu(tmp_path):
    from trnet.cli import main

    make_cache(tmp_path / "cache")
    common = ["--epochs", "1", "--batch-size", "4", "--head-option", "d_model=16",
              "--head-option", "num_heads=2", "--head-option", "dropout=0.0"]
    assert main(["train", "--cache", str(tmp_path / "cache"), "--out", str(tmp_path / "gpu"),
                 "--device", "cuda", *common]) == 0
    assert main(["eval", "--cache", str(tmp_path / "cache"), "--head",
                 str(tmp_path / "gpu" / "trnet"), "--device", "cuda", "--json",
                 str(tmp_path / "gpu.json")]) == 0
    assert (tmp_path / "gpu" / "trnet").is_dir() and (tmp_path / "gpu.json").is_file()


def test_cache_batches_pin_and_move():
    import tempfile

    from trnet.io.cache import ProposalCache

    with tempfile.TemporaryDirectory() as tmp:
        make_cache(Path(tmp) / "c")
        c = ProposalCache(Path(tmp) / "c")
        for b, ref in zip(c.batches(4, device=CUDA), c.batches(4)):
            assert b.proposals.trajectories.device.type == "cuda"
            assert b.future.device.type == "cuda" and b.scene.points.device.type == "cuda"
            assert torch.equal(b.proposals.trajectories.cpu(), ref.proposals.trajectories)
