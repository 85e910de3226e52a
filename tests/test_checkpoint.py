"""save_pretrained / from_pretrained: bit-exact round trips, clear errors, atomic writes."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import trnet
from trnet import TRNet, TRNetConfig
from trnet.errors import CheckpointError
from trnet.io.checkpoint import (
    CONFIG_NAME,
    WEIGHTS_NAME,
    atomic_write,
    read_head,
    read_metadata,
    save_tensors,
)


def head(**kw):
    torch.manual_seed(0)
    return TRNet(TRNetConfig(feature_dim=8, num_modes=3, horizon=5, d_model=16, num_heads=2, **kw))


def test_bit_exact_round_trip(tmp_path):
    m = head()
    m.save_pretrained(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == [WEIGHTS_NAME, CONFIG_NAME]
    back = TRNet.from_pretrained(tmp_path)
    assert back.config == m.config
    a, b = m.state_dict(), back.state_dict()
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) and a[k].dtype == b[k].dtype for k in a)
    meta = read_metadata(tmp_path / WEIGHTS_NAME)
    assert meta["format"] == "trnet-head" and meta["trnet_version"]
    assert json.loads(meta["config"]) == m.config.to_dict()
    # only the head's weights: no pickle, a few hundred KB
    assert (tmp_path / WEIGHTS_NAME).read_bytes()[:8] != b"\x80\x02\x8a\x0a"


def test_missing_and_truncated_files_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="not a directory"):
        TRNet.from_pretrained(tmp_path / "nope")
    head().save_pretrained(tmp_path)
    w = tmp_path / WEIGHTS_NAME
    data = w.read_bytes()
    w.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=f"{WEIGHTS_NAME}.*truncated or corrupt"):
        TRNet.from_pretrained(tmp_path)
    w.unlink()
    with pytest.raises(FileNotFoundError, match=WEIGHTS_NAME):
        TRNet.from_pretrained(tmp_path)
    (tmp_path / CONFIG_NAME).write_text("{not json")
    with pytest.raises(ValueError, match=f"{CONFIG_NAME}.*not valid JSON"):
        TRNet.from_pretrained(tmp_path)


def _rewrite_pair(directory, cfg, state):
    """A consistent pair whose config is ``cfg`` (both copies) and whose tensors are ``state``."""
    save_tensors(directory / WEIGHTS_NAME, state,
                 metadata={"format": "trnet-head", "config": json.dumps(cfg, sort_keys=True)})
    (directory / CONFIG_NAME).write_text(json.dumps(cfg))


def test_mismatched_weights_list_the_keys(tmp_path):
    m = head(use_pia=False)
    m.save_pretrained(tmp_path)
    cfg = json.loads((tmp_path / CONFIG_NAME).read_text())
    cfg["use_pia"] = True
    cfg["d_model"] = 32
    _rewrite_pair(tmp_path, cfg, m.state_dict())
    with pytest.raises(ValueError) as e:
        TRNet.from_pretrained(tmp_path)
    msg = str(e.value)
    assert WEIGHTS_NAME in msg and "missing keys" in msg and "pia.attn.lin_q.weight" in msg
    assert "mis-shaped keys" in msg and "feature_proj.0.weight: expected [32, 8], got [16, 8]" in msg
    cfg["d_model"] = 16
    cfg["use_pia"] = False
    cfg["use_tqsa"] = False
    _rewrite_pair(tmp_path, cfg, m.state_dict())
    with pytest.raises(ValueError, match=r"unexpected keys \[.*tqsa\."):
        TRNet.from_pretrained(tmp_path)
    cfg["bogus"] = 1
    (tmp_path / CONFIG_NAME).write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match="unknown TRNetConfig fields \\['bogus'\\]"):
        TRNet.from_pretrained(tmp_path)


def test_edited_config_is_refused_naming_the_fields(tmp_path):
    """Issue 13 §3: tube_radius 20 -> 2, group_distance -> 100, predict_residual -> false in the
    JSON loaded silently and moved outputs by metres."""
    head(tube_radius=20.0, identity_init=False).save_pretrained(tmp_path)
    cfg = json.loads((tmp_path / CONFIG_NAME).read_text())
    cfg.update(tube_radius=2.0, group_distance=100.0, predict_residual=False)
    (tmp_path / CONFIG_NAME).write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError) as e:
        TRNet.from_pretrained(tmp_path)
    msg = str(e.value)
    assert str(tmp_path) in msg and "3 field(s)" in msg
    for field in ("tube_radius: 2.0", "group_distance: 100.0", "predict_residual: False"):
        assert field in msg


def test_new_config_beside_old_weights_is_refused(tmp_path):
    """An interrupted save (new JSON, old weights) must not load."""
    head(tube_radius=20.0).save_pretrained(tmp_path)
    old_weights = (tmp_path / WEIGHTS_NAME).read_bytes()
    head(tube_radius=5.0).save_pretrained(tmp_path)
    (tmp_path / WEIGHTS_NAME).write_bytes(old_weights)
    with pytest.raises(CheckpointError, match="tube_radius: 5.0 in trnet_config.json, 20.0"):
        TRNet.from_pretrained(tmp_path)


@pytest.mark.parametrize("where", [0.5, 0.9, 0.999])
def test_flipped_byte_in_the_tensors_is_caught(tmp_path, where):
    head().save_pretrained(tmp_path)
    w = tmp_path / WEIGHTS_NAME
    data = bytearray(w.read_bytes())
    i = int(len(data) * where)
    data[i] ^= 0x01
    w.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=f"{WEIGHTS_NAME}.*content hash mismatch"):
        TRNet.from_pretrained(tmp_path)


def test_identical_weights_give_identical_bytes_across_processes(tmp_path):
    code = ("import sys, torch; from trnet import TRNet, TRNetConfig; torch.manual_seed(0); "
            "TRNet(TRNetConfig(feature_dim=8, num_modes=3, horizon=5, d_model=16, num_heads=2))"
            ".save_pretrained(sys.argv[1])")
    for k in range(3):
        subprocess.run([sys.executable, "-c", code, str(tmp_path / str(k))], check=True)
    blobs = {(tmp_path / str(k) / WEIGHTS_NAME).read_bytes() for k in range(3)}
    assert len(blobs) == 1
    raw = blobs.pop()
    header = json.loads(raw[8:8 + int.from_bytes(raw[:8], "little")])
    keys = list(header["__metadata__"])
    assert keys == sorted(keys) and "content_sha256" in keys


LEGACY_HEADS = [Path(__file__).parents[1] / "examples/pgp/weights/trnet"]


def test_the_retrained_demo_head_is_hashed_and_checked():
    files = read_head(Path(trnet.__file__).parent / "assets/demo/weights/trnet")
    assert files.checked and files.config.identity_init


@pytest.mark.parametrize("directory", LEGACY_HEADS, ids=lambda p: p.parts[-3])
def test_committed_legacy_heads_load_unchecked(directory, tmp_path):
    files = read_head(directory)
    assert not files.checked  # saved before the content hash: legacy, unchecked
    m = TRNet.from_pretrained(directory)
    m.save_pretrained(tmp_path)  # re-saved: now hashed, and the same tensors
    again = read_head(tmp_path)
    assert again.checked
    a, b = m.state_dict(), TRNet.from_pretrained(tmp_path).state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_provenance_round_trip(tmp_path):
    prov = {"first_stage_weights_sha256": "ab" * 32, "data": "av1:DIR"}
    head().save_pretrained(tmp_path, provenance=prov)
    assert read_head(tmp_path).provenance == prov


def test_failed_write_leaves_the_old_file_and_no_temp(tmp_path):
    target = tmp_path / "x.bin"
    target.write_bytes(b"old")

    def boom(tmp):
        with open(tmp, "wb") as f:
            f.write(b"half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        atomic_write(target, boom)
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["x.bin"]
