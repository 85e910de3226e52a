"""The messages of the command line and of the checks it reaches: each says what is wrong and
what to do, before any work is done or anything is written."""

from __future__ import annotations

import importlib
import math
import sys
from pathlib import Path

import pytest
import torch

import trnet
from trnet import Proposals
from trnet.cli import build_parser, main
from trnet.data.av1 import HEADER
from trnet.data.sources import parse_spec

ASSETS = Path(trnet.__file__).parent / "assets"
UNKNOWN = "unknown adapter mlp; bundled: baseline, cv, hivt, pgp; or MODULE:CALLABLE"


def run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def av1_folder(root: Path, n: int = 2) -> Path:
    """``n`` small but well-formed Argoverse 1 sequences (50 steps: the target along +x, the AV
    along +y)."""
    root.mkdir(parents=True, exist_ok=True)
    for s in range(n):
        rows = []
        for k in range(50):
            t = f"{315971499.0 + 0.1 * k:.7f}"
            rows.append(f"{t},agent-{s},AGENT,{100 + 1.2 * k},200.0,MIA")
            rows.append(f"{t},av-{s},AV,90.0,{150 + 0.9 * k},MIA")
        (root / f"{s + 1}.csv").write_text(",".join(HEADER) + "\n" + "\n".join(rows) + "\n")
    return root


# --- --adapter ----------------------------------------------------------------------------------
@pytest.mark.parametrize("argv", [
    ("eval", "--adapter", "mlp"),
    ("eval", "--adapter", "mlp", "--data", "av1:/nowhere"),
    ("cache", "--adapter", "mlp", "--data", "av1:/nowhere", "--out", "/nowhere/cache"),
])
def test_an_unknown_bare_adapter_name_is_named_before_anything_else(capsys, argv):
    code, _, err = run(capsys, *argv)
    assert code == 2
    assert f"trnet {argv[0]}: error: {UNKNOWN}" in err
    assert "--weights" not in err  # not the complaint about what a known adapter would need


def test_the_help_names_both_forms_of_adapter():
    text = build_parser().format_help()
    assert "--adapter NAME|MODULE:CALLABLE" in text
    assert "--adapter NAME " not in text and "--adapter NAME\n" not in text
    sub = build_parser()._subparsers._group_actions[0].choices  # type: ignore[union-attr]
    for name in ("cache", "eval"):
        assert "--adapter NAME|MODULE:CALLABLE" in sub[name].format_help()


# --- trnet cache without --map on AV1 ----------------------------------------------------------
def test_cache_on_av1_without_a_map_warns_in_one_line(tmp_path, capsys):
    data = av1_folder(tmp_path / "av1")
    code, out, err = run(capsys, "cache", "--adapter", "cv", "--data", f"av1:{data}",
                         "--out", str(tmp_path / "cache"))
    assert code == 0 and "wrote" in out
    lines = [ln for ln in err.splitlines() if "warning" in ln]
    assert len(lines) == 1
    assert lines[0].startswith("trnet cache: warning: ")
    assert "TQSA gets no map" in lines[0] and "--map navmap:MAPDIR" in lines[0]


def test_cache_with_a_map_spec_does_not_warn(tmp_path, capsys):
    data = av1_folder(tmp_path / "av1")
    code, _, err = run(capsys, "cache", "--adapter", "cv", "--data", f"av1:{data}",
                       "--map", f"navmap:{tmp_path / 'no-maps'}", "--out", str(tmp_path / "c"))
    assert "TQSA" not in err  # (the missing map folder is an error of its own)


# --- trnet export without the deploy extra ------------------------------------------------------
@pytest.mark.parametrize("missing", ["onnx", "onnxscript"])
def test_export_without_the_deploy_extra_says_how_before_writing(tmp_path, capsys,
                                                                 monkeypatch, missing):
    monkeypatch.setitem(sys.modules, missing, None)  # import fails, find_spec finds nothing
    out = tmp_path / "out"
    out.mkdir()
    code, _, err = run(capsys, "export", "--head", str(ASSETS / "hivt" / "trnet"),
                       "--out", str(out / "head"))
    assert code == 2
    assert "pip install 'trnet[deploy]'" in err and "--no-onnx" in err
    listed = err.split("missing: ", 1)[1].split(")", 1)[0].split(", ")
    assert missing in listed  # (on the README's install, without the extra, both are listed)
    assert not any(out.iterdir())  # nothing written, not even the .pt2


def test_export_no_onnx_skips_the_check(monkeypatch):
    from trnet.cli import commands

    monkeypatch.setitem(sys.modules, "onnxscript", None)
    assert "onnxscript" in commands.missing_onnx_modules()
    called: dict = {}
    module = importlib.import_module("trnet.deploy.export")  # (trnet.deploy.export, the module)
    monkeypatch.setattr(module, "export", lambda *a, **k: called.setdefault("k", k) and {})
    assert main(["export", "--head", "h", "--out", "o", "--no-onnx"]) == 0
    assert called["k"]["onnx"] is False


# --- data specs ---------------------------------------------------------------------------------
def test_a_bad_data_spec_lists_compact_as_a_file():
    with pytest.raises(ValueError) as e:
        parse_spec("compact2:/x")
    msg = str(e.value)
    assert "compact:FILE" in msg and "compact:DIR" not in msg and "av1:DIR" in msg
    assert "got 'compact2:/x'" in msg


# --- the frame check's hint ---------------------------------------------------------------------
def test_the_frame_hint_names_to_scene():
    g = torch.Generator().manual_seed(0)
    N, F = 6, 30
    origins = torch.randn(1, N, 2, generator=g) * 10 + 30
    headings = (torch.rand(1, N, generator=g) * 2 - 1) * math.pi
    steps = torch.arange(1, F + 1).float()[:, None] * torch.tensor([1.0, 0.0])
    local = steps.expand(1, N, 3, F, 2)  # each agent's own frame: along +x from (0, 0)
    p = Proposals(local, torch.full((1, N, 3), 1 / 3), torch.zeros(1, N, 3, 4), origins,
                  headings)
    with pytest.raises(ValueError, match=r"trnet\.model\.to_scene\(traj, origins, "
                                         r"trnet\.model\.rotation\(headings\)\)"):
        p.validate()


def test_evaluate_without_targets_names_callable_adapter_targets():
    from trnet.adapter import CallableAdapter, targets_of

    with pytest.raises(ValueError, match=r"CallableAdapter\(fn, targets=targets\), where "
                                         r"targets\(batch\) returns \(future \[B,N,F,2\]"):
        targets_of(CallableAdapter(lambda p, b: None), "trnet.evaluate")


@pytest.mark.parametrize("command", [["train", "--cache", "C", "--out", "O"],
                                     ["cache", "--adapter", "cv", "--data", "sim:D", "--out", "O"],
                                     ["eval", "--cache", "C", "--head", "H"], ["bench"]])
def test_device_is_checked_in_one_line(command, capsys):
    from trnet.cli import main

    assert main([*command, "--device", "gpu"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "--device" in err and "'gpu'" in err and "cuda:N" in err
    if not torch.cuda.is_available():
        assert main([*command, "--device", "cuda"]) == 2
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and "--device" in err and "'cuda'" in err and "expected cpu" in err


# --- numeric options: ranges checked, one line naming the option ---------------------------------
@pytest.mark.parametrize("argv,option,expected", [
    (["train", "--cache", "C", "--out", "O", "--batch-size", "-1"], "--batch-size", ">= 1"),
    (["eval", "--cache", "C", "--head", "H", "--batch-size", "0"], "--batch-size", ">= 1"),
    (["train", "--cache", "C", "--out", "O", "--val-fraction", "1"], "--val-fraction", "(0, 1)"),
    (["train", "--cache", "C", "--out", "O", "--val-fraction", "2"], "--val-fraction", "(0, 1)"),
    (["train", "--cache", "C", "--out", "O", "--val-fraction", "-0.5"], "--val-fraction",
     "(0, 1)"),
    (["train", "--cache", "C", "--out", "O", "--val-fraction", "0"], "--val-fraction", "(0, 1)"),
    (["train", "--cache", "C", "--out", "O", "--epochs", "-3"], "--epochs", ">= 1"),
    (["train", "--cache", "C", "--out", "O", "--lr", "nan"], "--lr", ">= 0"),
    (["eval", "--cache", "C", "--head", "H", "--k", "0"], "--k", ">= 1"),
    (["cache", "--adapter", "cv", "--data", "D", "--out", "O", "--limit", "x"], "--limit",
     ">= 1"),
])
def test_a_numeric_option_out_of_range_is_one_line_naming_it(capsys, argv, option, expected):
    with pytest.raises(SystemExit) as e:
        build_parser().parse_args(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and f"argument {option}: expected" in err and expected in err, err
    assert f"see trnet {argv[0]} --help" in err


def test_k_above_the_number_of_modes_is_refused(tmp_path, capsys):
    from helpers import make_cache

    from trnet import TRNet, TRNetConfig

    make_cache(tmp_path / "cache")  # 3 modes
    TRNet(TRNetConfig(feature_dim=8, num_modes=3, horizon=6)).save_pretrained(tmp_path / "head")
    code, _, err = run(capsys, "eval", "--cache", str(tmp_path / "cache"), "--head",
                       str(tmp_path / "head"), "--k", "3", "--k", "4")
    assert code == 2
    assert f"--k: expected at most the number of modes of the cache {tmp_path / 'cache'} (3), " \
           "got 4" in err
    code, out, _ = run(capsys, "eval", "--cache", str(tmp_path / "cache"), "--head",
                       str(tmp_path / "head"), "--k", "3")
    assert code == 0 and "minFDE3" in out
