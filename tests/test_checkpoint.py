"""save_pretrained / from_pretrained: bit-exact round trips, clear errors, atomic writes."""

import json

import pytest
import torch

from trnet import TRNet, TRNetConfig
from trnet.checkpoint import CONFIG_NAME, WEIGHTS_NAME, atomic_write, read_metadata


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


def test_mismatched_weights_list_the_keys(tmp_path):
    head(use_pia=False).save_pretrained(tmp_path)
    cfg = json.loads((tmp_path / CONFIG_NAME).read_text())
    cfg["use_pia"] = True
    cfg["d_model"] = 32
    (tmp_path / CONFIG_NAME).write_text(json.dumps(cfg))
    with pytest.raises(ValueError) as e:
        TRNet.from_pretrained(tmp_path)
    msg = str(e.value)
    assert WEIGHTS_NAME in msg and "missing keys" in msg and "pia.attn.lin_q.weight" in msg
    assert "mis-shaped keys" in msg and "feature_proj.0.weight: expected [32, 8], got [16, 8]" in msg
    cfg["d_model"] = 16
    cfg["use_pia"] = False
    cfg["use_tqsa"] = False
    (tmp_path / CONFIG_NAME).write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match=r"unexpected keys \[.*tqsa\."):
        TRNet.from_pretrained(tmp_path)
    cfg["bogus"] = 1
    (tmp_path / CONFIG_NAME).write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match="unknown TRNetConfig fields \\['bogus'\\]"):
        TRNet.from_pretrained(tmp_path)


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
