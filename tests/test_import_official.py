"""``trnet import``: the authors' official checkpoints as trnet weights folders (PGP's real file
from ../shared when present, HiVT's Lightning layout synthetic), and the bad inputs it refuses."""

import hashlib
import json
import os

import pytest
import torch
from helpers import SHARED_DATA, needs_shared

from trnet.adapters.pgp import PGP, PGPConfig, load_first_stage, read_official_state_dict
from trnet.adapters.pgp.checkpoint import implied_config_fields, load_official_checkpoint
from trnet.adapters.pgp.config import AggregatorConfig, DecoderConfig, EncoderConfig
from trnet.cli import main as cli
from trnet.errors import CheckpointError

torch.set_num_threads(1)

OFFICIAL = SHARED_DATA / "official" / "pgp" / "PGP_lr-scheduler.tar"
needs_official = pytest.mark.skipif(
    not OFFICIAL.is_file(), reason=f"not present: {OFFICIAL} (the authors' PGP weights)")
SN = SHARED_DATA / "scenarionet"


def _import(adapter, official, out):
    return cli(["import", "--adapter", adapter, "--official", str(official), "--out", str(out)])


# --- the real PGP file ----------------------------------------------------------------------
@needs_official
def test_official_pgp_imports_into_a_weights_folder(tmp_path):
    out = tmp_path / "w"
    assert _import("pgp", OFFICIAL, out) == 0
    info = json.loads((out / "weights.json").read_text())
    sha = hashlib.sha256(OFFICIAL.read_bytes()).hexdigest()
    assert info["official"] == {"file": OFFICIAL.name, "sha256": sha}
    assert (info["adapter"], info["past"], info["future"], info["map"]) == ("pgp", 31, 64, None)
    assert sorted(p.name for p in out.iterdir()) == ["first_stage", "weights.json"]
    # the folder loads, and holds exactly the official tensors (strict, every key)
    first = load_first_stage(out / "first_stage")
    official = read_official_state_dict(OFFICIAL)
    mine = first.predictor.state_dict()
    assert sorted(mine) == sorted(official) and len(mine) == 77
    assert all(torch.equal(mine[k], official[k]) for k in mine)
    # the Python API records the same provenance
    model = load_official_checkpoint(OFFICIAL)
    assert model.checkpoint_info["sha256"] == sha
    # a second import into the same folder is refused, naming it
    assert _import("pgp", OFFICIAL, out) == 2


@needs_official
@needs_shared("scenarionet/nuscenes_1")
def test_imported_pgp_evaluates_and_caches_through_the_cli(tmp_path, capsys):
    out = tmp_path / "w"
    assert _import("pgp", OFFICIAL, out) == 0
    res = tmp_path / "r.json"
    data = f"scenarionet:{SN / 'nuscenes_1'}"
    rc = cli(["eval", "--adapter", "pgp", "--weights", str(out), "--data", data, "--limit", "1",
              "--convention", "nuscenes", "--k", "10", "--k", "5", "--json", str(res)])
    assert rc == 0
    err = capsys.readouterr().err
    assert "evaluating the first stage alone" in err and str(out / "trnet") in err
    r = json.loads(res.read_text())
    assert r["refined"] is None and r["k"] == 10 and r["num_samples"] > 0
    cache = tmp_path / "cache"
    assert cli(["cache", "--adapter", "pgp", "--weights", str(out), "--data", data,
                "--limit", "1", "--out", str(cache)]) == 0
    assert cache.is_dir()


# --- bad inputs -----------------------------------------------------------------------------
def _small_pgp_config():
    return PGPConfig(encoder=EncoderConfig(node_enc_size=16, target_agent_enc_size=16),
                     aggregator=AggregatorConfig(node_enc_size=16, target_agent_enc_size=16,
                                                 emb_size=64),
                     decoder=DecoderConfig(encoding_size=80, hidden_size=64))


def test_another_pgp_configuration_is_refused_naming_keys_and_fields(tmp_path, capsys):
    cfg = _small_pgp_config()
    path = tmp_path / "other.tar"
    torch.save({"epoch": 3, "model_state_dict": PGP(cfg).state_dict()}, path)
    assert implied_config_fields(PGP(cfg).state_dict())["encoder.node_enc_size"] == 16
    with pytest.raises(CheckpointError) as e:
        load_official_checkpoint(path)
    msg = str(e.value)
    assert str(path) in msg
    assert "encoder.node_encoder.weight_hh_l0: expected [96, 32], got [48, 16]" in msg
    assert "encoder.node_enc_size: expected 32, got 16" in msg
    assert "aggregator.emb_size: expected 128, got 64" in msg
    assert "decoder.hidden_size: expected 128, got 64" in msg
    # its own config loads it; the CLI refuses it with the same message and writes nothing
    assert load_official_checkpoint(path, config=cfg).config == cfg
    out = tmp_path / "w"
    assert _import("pgp", path, out) == 2
    assert "encoder.node_enc_size: expected 32, got 16" in capsys.readouterr().err
    assert not out.exists() and not list(tmp_path.glob(".w.*"))


class _Evil:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.mkdir, (self.marker,))


def test_a_pickle_with_a_forbidden_global_is_refused_without_running_it(tmp_path, capsys):
    marker = tmp_path / "ran"
    path = tmp_path / "evil.tar"
    torch.save({"model_state_dict": PGP().state_dict(), "extra": _Evil(str(marker))}, path)
    with pytest.raises(CheckpointError) as e:
        read_official_state_dict(path)
    assert str(path) in str(e.value) and "weights_only" in str(e.value)
    for adapter in ("pgp", "hivt"):
        assert _import(adapter, path, tmp_path / f"w_{adapter}") == 2
        err = capsys.readouterr().err
        assert str(path) in err, err
        assert not (tmp_path / f"w_{adapter}").exists()
    assert not marker.exists()  # os.mkdir never ran


def test_a_truncated_checkpoint_names_itself(tmp_path, capsys):
    whole = tmp_path / "whole.pt"
    torch.save({"model_state_dict": {"w": torch.arange(1000.0)}}, whole)
    cut = tmp_path / "cut.tar"
    data = whole.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError) as e:
        read_official_state_dict(cut)
    assert str(cut) in str(e.value) and "truncated" in str(e.value)
    assert _import("pgp", cut, tmp_path / "w") == 2
    assert str(cut) in capsys.readouterr().err


def test_not_a_state_dict_and_a_bad_out_are_refused(tmp_path, capsys):
    path = tmp_path / "list.pt"
    torch.save([1, 2, 3], path)
    assert _import("pgp", path, tmp_path / "w") == 2
    assert str(path) in capsys.readouterr().err
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "keep.txt").write_text("mine")
    torch.save(PGP().state_dict(), tmp_path / "bare.pt")  # a bare state dict is accepted ...
    assert _import("pgp", tmp_path / "bare.pt", busy) == 2  # ... but not into a used folder
    err = capsys.readouterr().err
    assert f"--out {busy}" in err and "keep.txt" in err
    assert sorted(p.name for p in busy.iterdir()) == ["keep.txt"]
    assert _import("pgp", tmp_path / "bare.pt", tmp_path / "fresh") == 0
    info = json.loads((tmp_path / "fresh" / "weights.json").read_text())
    assert info["official"]["file"] == "bare.pt"


# --- HiVT's Lightning layout ----------------------------------------------------------------
def test_synthetic_hivt_lightning_checkpoint_round_trips(tmp_path):
    from trnet.adapters.hivt import first_stage as hivt_fs
    from trnet.adapters.hivt.model import HiVT, HiVTConfig

    torch.manual_seed(0)
    cfg = HiVTConfig(embed_dim=32)
    model = HiVT(cfg)
    ckpt = {"epoch": 63, "global_step": 1234, "pytorch-lightning_version": "1.5.2",
            "state_dict": {f"model.{k}": v for k, v in model.state_dict().items()},
            "hyper_parameters": {"embed_dim": 32, "historical_steps": cfg.historical_steps}}
    path = tmp_path / "HiVT-32.ckpt"
    torch.save(ckpt, path)
    out = tmp_path / "w"
    assert _import("hivt", path, out) == 0
    info = json.loads((out / "weights.json").read_text())
    assert info["adapter"] == "hivt" and info["map"] == "navmap"
    assert (info["past"], info["future"]) == (cfg.historical_steps, cfg.future_steps)
    assert info["official"]["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
    assert (info["official"]["epoch"], info["official"]["global_step"]) == (63, 1234)
    loaded = hivt_fs.load_first_stage(out / "first_stage").predictor
    assert loaded.config.embed_dim == 32
    ref = model.state_dict()
    got = loaded.state_dict()
    assert sorted(got) == sorted(ref) and all(torch.equal(got[k], ref[k]) for k in ref)
