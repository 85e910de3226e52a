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
