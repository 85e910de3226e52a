"""Old module paths keep working for one release: each warns and forwards to the new module."""

from __future__ import annotations

import importlib
import subprocess
import sys
import warnings

import pytest

import trnet
from trnet import _compat

OLD_NAMES = {  # an old path and a name users imported from it -> where it lives now
    "trnet.ops": ("tube_mask", "trnet.model.masks"),
    "trnet.dense": ("dense_attention", "trnet.model.neighbours"),
    "trnet.metrics": ("ForecastMetrics", "trnet.evaluation.metrics"),
    "trnet.export": ("export", "trnet.deploy.export"),
    "trnet.cache": ("ProposalCache", "trnet.io.cache"),
    "trnet.checkpoint": ("save_tensors", "trnet.io.checkpoint"),
    "trnet.train": ("fit", "trnet.training.loop"),
    "trnet.jobs": ("FirstStage", "trnet.adapter"),
    "trnet.baseline": ("BaselinePredictor", "trnet.adapters.baseline"),
    "trnet.constant_velocity": ("ConstantVelocity", "trnet.adapters.constant_velocity"),
    "trnet.smartrefine": ("SmartRefine", "trnet.heads.smartrefine"),
    "trnet.viz": ("plot_examples", "trnet.evaluation.pictures"),
}


@pytest.mark.parametrize("old", sorted(_compat.MOVED))
def test_every_old_path_warns_and_names_its_new_home(old):
    sys.modules.pop(old, None)
    with pytest.warns(DeprecationWarning, match=f"{old} moved to {_compat.MOVED[old][0]}"):
        mod = importlib.import_module(old)
    with pytest.raises(AttributeError, match="no attribute 'no_such_name'"):
        mod.no_such_name  # noqa: B018


@pytest.mark.parametrize("old", sorted(OLD_NAMES))
def test_old_paths_give_the_same_objects(old):
    name, new = OLD_NAMES[old]
    if old == "trnet.viz":
        pytest.importorskip("matplotlib", reason="trnet.evaluation.pictures needs the viz extra")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        got = getattr(importlib.import_module(old), name)
    assert got is getattr(importlib.import_module(new), name)


def test_a_users_first_stage_built_from_the_old_path_is_accepted():
    """Users' ``MODULE:CALLABLE`` first stages return ``trnet.jobs.FirstStage`` today."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        from trnet.jobs import FIRST_STAGES, FirstStage, cv_first_stage
    assert FirstStage is trnet.FirstStage
    assert isinstance(cv_first_stage(None), trnet.FirstStage)
    assert set(FIRST_STAGES) == {"baseline", "cv", "hivt", "pgp"}


def test_python_dash_m_on_an_old_path_runs_the_new_main():
    r = subprocess.run([sys.executable, "-m", "trnet.neighbour_stats", "--help"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "--cache" in r.stdout and "moved to trnet.bench.neighbours" in r.stderr


def test_wrap_is_one_function():
    assert trnet.TRNet.wrap.__func__.__doc__ == trnet.wrap.__doc__
    assert trnet.tube_mask is importlib.import_module("trnet.model.masks").tube_mask


def test_the_old_model_module_names_are_all_still_there():
    """``trnet.model`` was one module: every public name it held still imports from it."""
    import trnet.head
    import trnet.model as m

    for name in ("TRNet", "RefinementStage", "ModeScorer", "GatedCrossAttention",
                 "TubeQuerySceneAttention", "ProposalInteractionAttention", "mlp", "rotation",
                 "to_local", "to_scene", "target_bytes", "num_parameters"):
        assert hasattr(m, name), name
    for name in ("zero_padding", "check_sizes", "check_future", "scatter_targets"):
        with pytest.warns(DeprecationWarning, match=f"trnet.model.{name} moved to trnet.head"):
            assert getattr(m, name) is getattr(trnet.head, name)
