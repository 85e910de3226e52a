"""Device-clean code, checked without a GPU.

Every tensor trnet makes inside a forward pass, a loss, the metrics, collate, the proposal cache,
training and the exported module must be made on its inputs' device (and in their dtype). A GPU
is not needed to check that: the calls run with PyTorch's default device set to ``meta``
(:func:`on_meta`, ``with torch.device("meta")``) while the inputs and the model stay on the CPU.
A factory call that forgets ``device=`` (``torch.zeros(n)``, ``torch.arange(n)``,
``torch.tensor(x)``) then makes a meta tensor: the call fails loudly (``Tensor on device meta is
not on the expected device cpu``, or a meta tensor that has no data to read), or its result
comes back on meta. :func:`check` asserts every tensor of the result is on the CPU and equals,
dtype included, the same call without the meta context.

Where PyTorch's own code cannot run under a meta default device (AdamW makes its ``step``
counters with ``torch.tensor(0.0)`` and reads them with ``.item()``, ``fit``), the call runs
under :func:`package_meta`: the same rule, applied only to the factory calls made from trnet's
own source files (``trnet/`` and ``adapters/``), found by the calling frame.

:func:`on_foreign_defaults` also sets the default dtype to float64 around float32 inputs: a
factory call that forgets ``dtype=`` then promotes the result to float64 (every dtype is
compared with the reference's).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import torch
from helpers import make_cache, perturb, random_inputs
from torch.overrides import TorchFunctionMode

import trnet
from trnet import Proposals, SceneContext, TRNet, TRNetConfig, TwoStage

torch.set_num_threads(1)

ROOT = Path(__file__).resolve().parents[1]
HIVT_FIRST_STAGE = ROOT / "trnet" / "assets" / "hivt" / "first_stage"
HIVT_HEAD = ROOT / "trnet" / "assets" / "hivt" / "trnet"
PGP_FIRST_STAGE = ROOT / "examples" / "pgp" / "weights" / "first_stage"
PACKAGE_DIRS = tuple(str(ROOT / d) + "/" for d in ("trnet", "adapters"))


# --- the checks ---------------------------------------------------------------------------------
def tensors(obj: Any, path: str = "out", seen: set[int] | None = None
            ) -> Iterator[tuple[str, torch.Tensor]]:
    """Every tensor in ``obj`` (dataclasses, NamedTuples, dicts, lists, tuples), with its path."""
    seen = set() if seen is None else seen
    if id(obj) in seen:
        return
    if isinstance(obj, torch.Tensor):
        yield path, obj
        return
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        seen.add(id(obj))
        for f in dataclasses.fields(obj):
            yield from tensors(getattr(obj, f.name), f"{path}.{f.name}", seen)
    elif isinstance(obj, dict):
        seen.add(id(obj))
        for k, v in obj.items():
            yield from tensors(v, f"{path}[{k!r}]", seen)
    elif isinstance(obj, (list, tuple)):
        seen.add(id(obj))
        for i, v in enumerate(obj):
            yield from tensors(v, f"{path}[{i}]", seen)


def assert_cpu_and_equal(got: Any, want: Any, plain: bool = False) -> None:
    """Every tensor of ``got`` is on the CPU and equals ``want``'s (NaN where it has NaN); with
    ``plain`` the result may hold no tensor (python numbers only)."""
    g, w = dict(tensors(got)), dict(tensors(want))
    assert g.keys() == w.keys()
    assert g or plain, "no tensor in the result"
    off = [f"{k} on {t.device}" for k, t in g.items() if t.device.type != "cpu"]
    assert not off, "tensors off the inputs' device: " + ", ".join(off)
    for k, t in g.items():
        assert t.dtype == w[k].dtype, f"{k}: {t.dtype}, without the context {w[k].dtype}"
        torch.testing.assert_close(t, w[k], rtol=0, atol=0, equal_nan=True, msg=k)
    if not isinstance(got, torch.Tensor):  # the non-tensor parts too (counts, floats)
        assert _plain(got) == _plain(want)


def _plain(obj: Any) -> Any:
    """``obj`` with its tensors left out (NaN floats as a string, so that they compare)."""
    if isinstance(obj, torch.Tensor):
        return None
    if isinstance(obj, float) and math.isnan(obj):
        return "nan"
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, (int, float, str, bool, type(None))):
        return obj
    return type(obj).__name__


@contextlib.contextmanager
def on_meta() -> Iterator[None]:
    """PyTorch's default device set to ``meta``: a factory call without ``device=`` makes a
    tensor with no data, on another device than the CPU inputs."""
    with torch.device("meta"):
        yield


@contextlib.contextmanager
def on_foreign_defaults() -> Iterator[None]:
    """The default device ``meta`` and the default dtype float64 (for float32 inputs)."""
    before = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        with torch.device("meta"):
            yield
    finally:
        torch.set_default_dtype(before)


def _factories() -> set:
    try:
        from torch.utils._device import _device_constructors

        return set(_device_constructors())
    except ImportError:  # a future PyTorch that moved it: the usual ones
        return {torch.empty, torch.zeros, torch.ones, torch.full, torch.arange, torch.eye,
                torch.linspace, torch.rand, torch.randn, torch.randint, torch.randperm,
                torch.tensor, torch.as_tensor, torch.asarray, torch.scalar_tensor}


class _PackageMeta(TorchFunctionMode):
    """``torch.device("meta")`` for the factory calls whose caller is a trnet source file."""

    def __init__(self) -> None:
        super().__init__()
        self.factories = _factories()
        self.calls: list[str] = []

    def __torch_function__(self, func, types, args=(), kwargs=None):  # type: ignore[no-untyped-def]
        kwargs = dict(kwargs or {})
        if func in self.factories and kwargs.get("device") is None:
            caller = sys._getframe(1)
            name = caller.f_code.co_filename
            if name.startswith(PACKAGE_DIRS):
                kwargs["device"] = "meta"
                self.calls.append(f"{Path(name).relative_to(ROOT)}:{caller.f_lineno} "
                                  f"{getattr(func, '__name__', func)}")
        return func(*args, **kwargs)


@contextlib.contextmanager
def package_meta() -> Iterator[_PackageMeta]:
    """Like :func:`on_meta`, but only for factory calls made from trnet's own source files
    (``trnet/``, ``adapters/``); PyTorch's internals keep the CPU. ``mode.calls`` lists the
    offending calls (``file:line function``)."""
    with _PackageMeta() as mode:
        yield mode


def check(fn: Callable[[], Any], context: Callable[[], Any] = on_meta,
          plain: bool = False) -> Any:
    """``fn()`` under ``context`` gives the result it gives without it, all on the CPU."""
    want = fn()
    with context():
        got = fn()
    assert_cpu_and_equal(got, want, plain)
    return got


def seeded(fn: Callable[[], Any], seed: int = 0) -> Callable[[], Any]:
    """``fn`` with the global generator seeded first (dropout in training mode)."""
    def run() -> Any:
        torch.manual_seed(seed)
        return fn()
    return run


def forward_and_loss(model: torch.nn.Module, p: Proposals, s: SceneContext | None,
                     future: torch.Tensor, future_mask: torch.Tensor | None = None,
                     backward: bool = False) -> Callable[[], Any]:
    """``model(p, s)``, its loss and (with ``backward``) the parameter gradients."""
    def run() -> Any:
        model.zero_grad(set_to_none=True)
        refined = model(p, s)
        loss = model.loss(refined, future, future_mask)
        grads = None
        if backward:
            loss["total"].backward()
            grads = {n: q.grad.clone() for n, q in model.named_parameters() if q.grad is not None}
        return {"refined": refined, "loss": loss, "grads": grads}
    return run


def test_the_checks_catch_a_factory_call_without_device() -> None:
    """The harness itself: a forgotten ``device=`` fails under each context."""
    x = torch.ones(3)

    def careless() -> torch.Tensor:
        return x + torch.arange(3)

    def careful() -> torch.Tensor:
        return x + torch.arange(3, device=x.device, dtype=x.dtype)

    for context in (on_meta, on_foreign_defaults):
        with pytest.raises((RuntimeError, AssertionError)):
            check(careless, context)
        check(careful, context)
    with pytest.raises(AssertionError, match="off the inputs' device"):
        check(lambda: torch.zeros(2))
    with pytest.raises(AssertionError, match="float64"):
        check(lambda: x + torch.zeros(3, device=x.device), on_foreign_defaults)
    with package_meta() as mode:
        careful()
        assert not mode.calls
    # the frame filter: the test's own calls are not trnet's; a call from a trnet file is
    with package_meta() as mode:
        assert torch.zeros(1).device.type == "cpu" and not mode.calls
        code = compile("made = torch.zeros(1)\nkept = torch.zeros(1, device='cpu')\n",
                       str(ROOT / "trnet" / "probe.py"), "exec")  # never written: a name only
        scope = {"torch": torch}
        exec(code, scope)
    assert scope["made"].device.type == "meta" and scope["kept"].device.type == "cpu"
    assert mode.calls == ["trnet/probe.py:1 zeros"]


# --- TRNet --------------------------------------------------------------------------------------
def small_trnet(**kw: Any) -> TRNet:
    cfg = TRNetConfig(**{"feature_dim": 16, "num_modes": 3, "horizon": 8, "d_model": 32,
                         "num_heads": 4, **kw})
    torch.manual_seed(0)
    return perturb(TRNet(cfg), scale=0.05)


def targets_of(p: Proposals) -> tuple[torch.Tensor, torch.Tensor]:
    future = p.trajectories[:, :, 0] + 0.3
    mask = torch.ones(future.shape[:-1], dtype=torch.bool)
    mask[:, 1, -2:] = False
    mask[0, 2] = False
    return future, mask


@pytest.mark.parametrize("kw", [
    {},
    {"num_stages": 2},
    {"num_stages": 3, "tube_radius": [20.0, 10.0, 5.0], "stage_loss_weights": [0.5, 1.0, 2.0]},
    {"num_stages": 2, "score_head": "per_mode", "max_tube_points": 4, "identity_init": False},
    {"memory_budget_mb": 0.001},  # refined in chunks of one target
    {"use_tqsa": False, "use_pia": False, "predict_residual": False, "identity_init": False},
], ids=["one-stage", "two-stages", "three-stages", "per-mode", "chunked", "ablated"])
def test_trnet_forward_loss_and_backward(kw: dict) -> None:
    model = small_trnet(**kw).train()
    p, s = random_inputs(dtype=torch.float32)
    tm = p.agent_mask.clone()
    tm[1, 3] = False  # a non-target passes through
    p = p.replace(target_mask=tm)
    future, mask = targets_of(p)
    out = check(seeded(forward_and_loss(model, p, s, future, mask, backward=True)))
    assert out["grads"] and len(out["refined"].stages) == model.config.num_stages
    model.eval()
    with torch.no_grad():
        check(forward_and_loss(model, p, s, future))
        check(forward_and_loss(model, p, None, future))  # no map: SceneContext.empty
        check(forward_and_loss(model, p, s, future), on_foreign_defaults)


def test_trnet_in_float64_history_no_targets_and_empty_maps() -> None:
    model = small_trnet(num_stages=2).double().eval()
    p, s = random_inputs(dtype=torch.float64)
    hist = p.origins[:, :, None] - torch.linspace(4, 0, 5, dtype=torch.float64)[:, None] * \
        torch.stack([p.headings.cos(), p.headings.sin()], -1)[:, :, None]
    future, mask = targets_of(p)
    with torch.no_grad():
        out = check(forward_and_loss(model, p.replace(history=hist), s, future, mask))
        assert out["refined"].trajectories.dtype == torch.float64
        none = p.replace(target_mask=torch.zeros_like(p.agent_mask))
        check(forward_and_loss(model, none, s, future))
        empty = SceneContext(s.points[:, :0], s.point_types[:, :0], s.point_mask[:, :0])
        check(forward_and_loss(model, p, empty, future, mask))
        check(forward_and_loss(model, p, SceneContext.empty(p.batch_size), future))


def test_public_masks() -> None:
    """trnet.tube_mask and trnet.group_mask (the *_reference loops beside them in
    trnet/model/masks.py are test oracles, never run by a forward pass, and left out)."""
    from trnet import group_mask, tube_mask

    p, s = random_inputs(dtype=torch.float32)
    check(lambda: (tube_mask(p.trajectories, s.points[:, None], 8.0),
                   tube_mask(p.trajectories, s.points[:, None], 8.0, s.point_mask[:, None]),
                   group_mask(p.trajectories, p.scores, 5.0, 0.1),
                   group_mask(p.trajectories, p.scores, 5.0, 0.1, p.agent_mask)))


def test_types_constructors_follow_their_inputs() -> None:
    """trnet.types: the default masks, from_list padding and SceneContext.empty."""
    p, s = random_inputs(dtype=torch.float32)

    def build() -> Any:
        q = Proposals(p.trajectories, p.scores, p.features, p.origins, p.headings,
                      history=p.trajectories[:, :, 0])
        lists = Proposals.from_list([p.trajectories[0], p.trajectories[1, :2]],
                                    [p.scores[0], p.scores[1, :2]],
                                    [p.features[0], p.features[1, :2]],
                                    [p.origins[0], p.origins[1, :2]],
                                    [p.headings[0], p.headings[1, :2]],
                                    target_mask=[p.agent_mask[0], p.agent_mask[1, :2]],
                                    history=[p.trajectories[0, :, 0], p.trajectories[1, :2, 0]])
        ctx = SceneContext.from_list([s.points[0], s.points[1, :3]],
                                     [s.point_types[0], s.point_types[1, :3]])
        return (q, lists.validate(), ctx.validate(), SceneContext.empty(2, device="cpu"),
                SceneContext.empty(2, device="cpu", dtype=torch.float32))

    check(build)
    got = check(lambda: build()[:-2], on_foreign_defaults)
    with on_foreign_defaults():  # no input to follow: the default dtype, or the one asked for
        empty = SceneContext.empty(2, dtype=torch.float32)
    assert empty.points.dtype == torch.float32 and empty.points.device.type == "cpu"
    assert got[1].scores[1, 2:].eq(1 / 3).all()  # from_list's padding, in the inputs' dtype


# --- SmartRefine --------------------------------------------------------------------------------
@pytest.mark.parametrize("kw", [{}, {"refine_num": 2, "carry_state": True,
                                     "max_context_points": 4}])
def test_smartrefine_forward_loss_and_backward(kw: dict) -> None:
    from trnet.heads.smartrefine import SmartRefine, SmartRefineConfig

    cfg = SmartRefineConfig(**{"feature_dim": 16, "num_modes": 3, "horizon": 8, "d_model": 32,
                               "num_heads": 4, "refine_num": 3, **kw})
    torch.manual_seed(0)
    model = perturb(SmartRefine(cfg)).train()
    p, s = random_inputs(dtype=torch.float32)
    future, mask = targets_of(p)
    check(seeded(forward_and_loss(model, p, s, future, mask, backward=True)))
    model.eval()
    with torch.no_grad():
        check(forward_and_loss(model, p, s, future))
        check(forward_and_loss(model, p, None, future))
        check(forward_and_loss(model, p, s, future), on_foreign_defaults)


def test_smartrefine_adaptive_stop_at_inference() -> None:
    from trnet.heads.smartrefine import SmartRefine, SmartRefineConfig

    cfg = SmartRefineConfig(feature_dim=16, num_modes=3, horizon=8, d_model=32, num_heads=4,
                            refine_num=3, stop_threshold=0.5)
    torch.manual_seed(0)
    model = perturb(SmartRefine(cfg)).eval()
    p, s = random_inputs(dtype=torch.float32)
    with torch.no_grad():
        check(lambda: model(p, s))


# --- scenes, collate and the proposal cache -----------------------------------------------------
def synthetic_scenes(n: int = 3, dt: float = 0.1) -> list:
    from trnet.bench.synthetic import synthetic_scene

    scenes = [synthetic_scene(10 + b, n_agents=5 + 2 * b, scene_id=str(b)) for b in range(n)]
    return [dataclasses.replace(s, dt=dt) for s in scenes]


def test_collate_makes_cpu_tensors_whatever_the_default_device() -> None:
    """collate builds from numpy: its tensors are the CPU's (a DataLoader worker's), never the
    default device's."""
    from trnet.data.batch import collate

    scenes = synthetic_scenes()
    check(lambda: collate(scenes, 20, 30))
    check(lambda: collate(scenes, 20, 30, max_agents=4, map_radius=30.0), on_foreign_defaults)


def test_proposal_cache_batches(tmp_path: Path) -> None:
    from trnet.io.cache import ProposalCache

    make_cache(tmp_path / "cache")

    def read() -> list:
        cache = ProposalCache(tmp_path / "cache")  # fresh: the shards are opened inside
        return list(cache.batches(4, shuffle=True, generator=torch.Generator().manual_seed(3)))

    batches = check(read)
    assert len(batches) == 3
    check(read, on_foreign_defaults)
    # shuffled by the global generator
    check(seeded(lambda: list(ProposalCache(tmp_path / "cache").batches(5, shuffle=True))))
    # the cached evaluation (trnet.evaluation.evaluators) over those batches
    from trnet.evaluation.evaluators import evaluate_cache

    head = small_trnet(feature_dim=8, horizon=6, num_stages=2).eval()
    with torch.no_grad():
        check(lambda: evaluate_cache(head, ProposalCache(tmp_path / "cache"), batch_size=5),
              plain=True)


def test_write_cache_makes_cpu_tensors(tmp_path: Path) -> None:
    """The shard offsets are written from the CPU, whatever the default device."""
    from trnet.io.cache import ProposalCache, write_cache

    make_cache(tmp_path / "cpu")
    batches = [(b.proposals, b.scene, b.future, b.future_mask, b.scene_ids)
               for b in ProposalCache(tmp_path / "cpu").batches(4)]
    with on_meta():
        write_cache(batches, tmp_path / "meta", meta={"what": "test"}, scenes_per_shard=5)
    got, want = (list(ProposalCache(tmp_path / d).batches(4)) for d in ("meta", "cpu"))
    assert_cpu_and_equal(got, want)


# --- training -----------------------------------------------------------------------------------
def test_fit_one_step_and_resume(tmp_path: Path) -> None:
    """``fit`` under :func:`package_meta`: under a plain meta default device AdamW's own
    ``torch.tensor(0.0)`` step counters (``torch.optim.adamw``, read with ``.item()``) would be
    meta tensors, so only trnet's factory calls are sent to meta here. The trained weights
    equal those of the same step without the context; a resumed run (``load_train_state``:
    ``torch.set_rng_state`` takes a CPU ``ByteTensor``) loads the state the same way."""
    from trnet.training.loop import TrainConfig, fit

    p, s = random_inputs(dtype=torch.float32)
    future, mask = targets_of(p)

    def train(out: Path, epochs: int = 1) -> dict:
        model = small_trnet(num_stages=2)

        def loss_fn(module: torch.nn.Module, batch: Any) -> dict:
            return module.loss(module(*batch[:2]), *batch[2:])

        cfg = TrainConfig(epochs=epochs, batch_size=2, lr=1e-3, seed=0)
        fit(model, loss_fn, lambda epoch, rank, world: [(p, s, future, mask)], 1, out, cfg,
            progress=False, allow_extend=True)
        return {k: v.clone() for k, v in model.state_dict().items()}

    want = train(tmp_path / "ref")
    with package_meta() as mode:
        got = train(tmp_path / "meta")
    assert not mode.calls, mode.calls
    assert_cpu_and_equal(got, want)
    want2 = train(tmp_path / "ref", epochs=2)  # resumes after epoch 1
    with package_meta() as mode:
        got2 = train(tmp_path / "meta", epochs=2)
    assert not mode.calls, mode.calls
    assert_cpu_and_equal(got2, want2)


def test_epoch_indices_and_global_mean() -> None:
    from trnet.training.loop import epoch_indices, global_mean

    with on_meta():
        order = epoch_indices(10, 3, 0, 1, 2)
    assert order == epoch_indices(10, 3, 0, 1, 2)
    a, b = torch.tensor(2.0), torch.tensor(3.0)
    check(lambda: global_mean([(a, torch.tensor(7.0)), (b, torch.tensor(3.0))]))


# --- metrics ------------------------------------------------------------------------------------
def metric_inputs(S: int = 7, M: int = 4, F: int = 6, seed: int = 0) -> tuple:
    g = torch.Generator().manual_seed(seed)
    traj = torch.randn(S, M, F, 2, generator=g).cumsum(2)
    scores = torch.softmax(torch.randn(S, M, generator=g), -1)
    future = traj[:, 0] + torch.randn(S, F, 2, generator=g)
    mask = torch.rand(S, F, generator=g) > 0.2
    mask[0] = False  # a skipped sample
    return traj, scores, future, mask


@pytest.mark.parametrize("convention", ["argoverse", "nuscenes"])
def test_forecast_metrics_and_evaluate(convention: str) -> None:
    from trnet.evaluation.metrics import ForecastMetrics, evaluate, evaluate_many, per_sample

    traj, scores, future, mask = metric_inputs()

    def stream() -> Any:
        m = ForecastMetrics(k=3, convention=convention)
        m.update(traj[:4], scores[:4], future[:4], mask[:4])
        m.update(traj[4:].numpy(), scores[4:].numpy(), future[4:].numpy())  # numpy, no mask
        return m.compute(), m.samples(), m.num_samples

    check(stream)
    check(stream, on_foreign_defaults)
    check(lambda: ForecastMetrics().samples())  # nothing seen yet
    check(lambda: per_sample(traj, scores, future, mask, k=2, convention=convention))
    check(lambda: (evaluate(traj, scores, future, mask, convention=convention),
                   evaluate_many(traj.double(), scores, future, None, ks=(1, 6))), plain=True)
    check(lambda: evaluate(traj[:0], scores[:0], future[:0]), plain=True)  # no sample: NaN


def test_paired_bootstrap() -> None:
    from trnet.evaluation.metrics import paired_bootstrap

    g = torch.Generator().manual_seed(0)
    a = torch.rand(50, generator=g) + 1.0
    b = a - 0.1 * torch.rand(50, generator=g)
    out = check(lambda: paired_bootstrap(a, b, resamples=300), plain=True)
    assert out["change"] < 0 and out["ci"][0] < out["ci"][1]
    check(lambda: paired_bootstrap(a.numpy(), (b > 1.5).numpy(), resamples=300, seed=2),
          on_foreign_defaults, plain=True)


# --- the exported module ------------------------------------------------------------------------
@pytest.mark.parametrize("targets", ["index", "mask"])
def test_deployable_head_in_eager_mode(targets: str) -> None:
    from trnet.deploy.export import deployable, example_inputs, graph_inputs

    head = small_trnet(num_stages=2, tube_k=8, group_k=6).eval()
    module = deployable(head, targets=targets)
    x = example_inputs(head, B=2, N=5, L=16, seed=1, targets=targets)
    with torch.no_grad():
        check(lambda: module(*x))
        check(lambda: module(*x), on_foreign_defaults)
    p, s = random_inputs(dtype=torch.float32)
    check(lambda: graph_inputs(p, s, targets=targets))
    check(lambda: graph_inputs(p, None, targets=targets))


@pytest.mark.parametrize("targets", ["index", "mask"])
def test_deploy_example_inputs_follow_the_head(targets: str) -> None:
    from trnet.deploy.export import example_inputs

    head = small_trnet(num_stages=2, tube_k=8, group_k=6).eval()
    check(lambda: example_inputs(head, B=2, N=5, L=16, seed=1, targets=targets))


# --- HiVT: the port, its input builder and its adapter ------------------------------------------
@pytest.fixture(scope="module")
def hivt_first_stage() -> Any:
    from trnet.adapter import load_first_stage

    return load_first_stage("hivt", HIVT_FIRST_STAGE)


def test_hivt_builder_and_port(hivt_first_stage: Any) -> None:
    from trnet.adapters.hivt import build_from_batch, build_scenes

    scenes = synthetic_scenes()
    hivt = hivt_first_stage.predictor.eval()
    native = check(lambda: build_scenes(scenes))
    check(lambda: build_scenes(scenes, center="av", agents="current", official_rounding=True))
    batch = hivt_first_stage.make_batch(scenes)
    check(lambda: build_from_batch(batch, 20, 30))
    without_windows = dataclasses.replace(batch, windows=None)  # lanes from the map points
    check(lambda: build_from_batch(without_windows, 20, 30))
    with torch.no_grad():
        check(lambda: hivt(native))


def test_hivt_adapter_forward_loss_and_targets(hivt_first_stage: Any) -> None:
    from trnet.adapters.hivt import HiVTAdapter, build_scenes

    hivt = hivt_first_stage.predictor
    batch = hivt_first_stage.make_batch(synthetic_scenes())
    adapter = HiVTAdapter()
    hivt.eval()
    with torch.no_grad():
        check(lambda: adapter(hivt, batch))
        check(lambda: adapter(hivt, batch), on_foreign_defaults)
        native = build_scenes(synthetic_scenes())
        check(lambda: HiVTAdapter(targets="all")(hivt, native))
        bare = {k: v for k, v in native.items() if k not in ("theta", "lane_positions", "slot")}
        check(lambda: adapter(hivt, bare))  # theta 0, map points from the lane edges, slots
        from trnet.bench.synthetic import synthetic_scene

        blind = build_scenes([synthetic_scene(3, with_map=False)])
        check(lambda: adapter(hivt, blind))  # no lanes: SceneContext.empty
        check(lambda: adapter.targets(native, hivt))
    hivt.train()  # HiVT's own loss in Proposals.first_stage_loss
    try:
        p = check(seeded(lambda: adapter(hivt, batch)))[0]
        assert p.first_stage_loss is not None
    finally:
        hivt.eval()


def test_shipped_hivt_pair_through_twostage(hivt_first_stage: Any) -> None:
    """The committed HiVT first stage and TRNet head (3 stages), forward and loss."""
    batch = hivt_first_stage.make_batch(synthetic_scenes())
    model = TwoStage.from_pretrained(HIVT_HEAD, hivt_first_stage.predictor,
                                     hivt_first_stage.adapter).eval()
    with torch.no_grad():
        check(lambda: (lambda r: (r, model.loss(r, batch)))(model(batch)))
        check(lambda: model(batch), on_foreign_defaults)
        check(lambda: trnet.evaluate(model, [batch]), plain=True)
    ends = TwoStage(hivt_first_stage.predictor, hivt_first_stage.adapter, model.trnet,
                    freeze=False).train()
    try:
        out = check(seeded(lambda: (lambda r: model.loss(r, batch) | ends.loss(r, batch))(
            ends(batch))))
        assert "first_stage" in out
    finally:
        ends.unwrap()
        hivt_first_stage.predictor.eval()


# --- PGP: the port, its batch and its adapter ---------------------------------------------------
@pytest.fixture(scope="module")
def pgp_first_stage() -> Any:
    from trnet.adapter import load_first_stage

    first = load_first_stage("pgp", PGP_FIRST_STAGE)
    for m in (first.predictor.aggregator, first.predictor.decoder):  # 100 samples, not 1000
        m.num_samples = 100
    return first


def test_pgp_batch_and_adapter(pgp_first_stage: Any) -> None:
    from trnet.adapters.pgp.batch import build_pgp_batch

    pgp, adapter = pgp_first_stage.predictor.eval(), pgp_first_stage.adapter
    batch = pgp_first_stage.make_batch(synthetic_scenes(2))
    pb = check(lambda: build_pgp_batch(batch))
    check(lambda: build_pgp_batch(batch, dtype=torch.float64), on_foreign_defaults)
    with torch.no_grad():
        check(lambda: adapter(pgp, batch))
        check(lambda: adapter(pgp, pb), on_foreign_defaults)
        check(lambda: adapter.targets(batch))
        check(lambda: adapter.targets(pb))


def test_pgp_adapter_loss_in_training_mode(pgp_first_stage: Any) -> None:
    from trnet.adapters.pgp import PGPAdapter
    from trnet.adapters.pgp.batch import build_pgp_batch

    pgp = pgp_first_stage.predictor
    pb = build_pgp_batch(pgp_first_stage.make_batch(synthetic_scenes(2)))
    adapter = PGPAdapter(seed=1, chunk_size=4)
    pgp.train()
    try:
        p = check(lambda: adapter(pgp, pb))[0]
    finally:
        pgp.eval()
    assert p.first_stage_loss is not None


# --- the other bundled first stages -------------------------------------------------------------
def test_baseline_and_constant_velocity_adapters() -> None:
    from trnet.adapters.baseline import BaselineAdapter, BaselineConfig, BaselinePredictor
    from trnet.adapters.constant_velocity import ConstantVelocity, ConstantVelocityAdapter
    from trnet.data.batch import collate

    batch = collate(synthetic_scenes(), 20, 30)
    torch.manual_seed(0)
    base = BaselinePredictor(BaselineConfig(past=20, horizon=30))
    for mode in (False, True):  # training mode: the predictor's own loss
        base.train(mode)
        check(seeded(lambda: BaselineAdapter()(base, batch)))
    cv = ConstantVelocity()
    check(lambda: ConstantVelocityAdapter()(cv, batch))
    check(lambda: ConstantVelocityAdapter()(cv, batch), on_foreign_defaults)
