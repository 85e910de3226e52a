"""The pure-PyTorch HiVT port: official state-dict layout, brute-force references for each block,
invariances, loss, and weight files (safetensors, official Lightning checkpoints)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from trnet.adapters.hivt import (
    CheckpointError,
    HiVT,
    HiVTConfig,
    build_scene,
    build_scenes,
    collate_inputs,
    config_from_state_dict,
    hivt_loss,
    hivt_training_loss,
    load_official_checkpoint,
    load_safetensors,
    save_safetensors,
)
from trnet.adapters.hivt.graph import rotation_matrices, scatter_sum, segment_softmax
from trnet.bench.synthetic import synthetic_scene

torch.set_num_threads(1)
FIXTURE = Path(__file__).parent / "fixtures" / "hivt_official_keys.json"


def official_layout(embed_dim: int) -> dict:
    return json.loads(FIXTURE.read_text())["configs"][f"embed_dim_{embed_dim}"]


@pytest.fixture(scope="module")
def model() -> HiVT:
    torch.manual_seed(0)
    return HiVT().eval()


@pytest.fixture(scope="module")
def data() -> dict:
    return build_scenes([synthetic_scene(1, n_agents=7), synthetic_scene(2, n_agents=5)])


# --- the official layout -----------------------------------------------------------------------
@pytest.mark.parametrize("embed_dim", [64, 128])
def test_state_dict_matches_official_keys_and_shapes(embed_dim: int) -> None:
    layout = official_layout(embed_dim)
    port = HiVT(embed_dim=embed_dim)
    got = {k: list(v.shape) for k, v in port.state_dict().items()}
    want = {k: s for k, s in layout["keys"]}
    assert sorted(got) == sorted(want)
    assert got == want
    assert sum(p.numel() for p in port.parameters()) == layout["num_parameters"]
    assert [n for n, _ in port.named_buffers()] == layout["buffers"]


def test_official_layout_state_dict_round_trip() -> None:
    """A state dict with the official names and shapes (random values) loads strictly, and the
    port gives it back unchanged."""
    gen = torch.Generator().manual_seed(3)
    sd = {k: torch.randn(s, generator=gen) for k, s in official_layout(64)["keys"]}
    port = HiVT()
    port.load_state_dict(sd, strict=True)
    back = port.state_dict()
    assert list(back) == list(port.state_dict())
    assert all(torch.equal(back[k], sd[k]) for k in sd)
    wrong = dict(sd)
    wrong.pop("decoder.pi.6.bias")
    with pytest.raises(RuntimeError, match="decoder.pi.6.bias"):
        HiVT().load_state_dict(wrong, strict=True)


def test_attn_mask_buffer_is_causal(model: HiVT) -> None:
    m = model.local_encoder.temporal_encoder.attn_mask
    assert m.shape == (21, 21)
    assert torch.equal(torch.isinf(m), torch.triu(torch.ones(21, 21, dtype=torch.bool), 1))
    assert float(m[~torch.isinf(m)].abs().max()) == 0.0


# --- message passing against brute force -------------------------------------------------------
def test_segment_softmax_and_sum_match_per_group_loops() -> None:
    gen = torch.Generator().manual_seed(0)
    index = torch.randint(0, 6, (40,), generator=gen)
    scores = torch.randn(40, 3, generator=gen) * 10
    out = segment_softmax(scores, index, 7)
    vals = torch.randn(40, 3, 2, generator=gen)
    summed = scatter_sum(vals, index, 7)
    for g in range(7):
        sel = index == g
        if sel.any():
            torch.testing.assert_close(out[sel], torch.softmax(scores[sel], 0))
        torch.testing.assert_close(summed[g], vals[sel].sum(0))
    assert torch.equal(summed[6], torch.zeros(3, 2))


def _attend_one(block, q_i, keys, values, h_i, x_i):
    """One target's gated attention update, written out."""
    H, d = block.num_heads, block.head_dim
    if keys.shape[0]:
        alpha = (q_i.view(H, d) * keys.view(-1, H, d)).sum(-1) / math.sqrt(d)  # [K,H]
        msg = (torch.softmax(alpha, 0).unsqueeze(-1) * values.view(-1, H, d)).sum(0).view(-1)
    else:
        msg = torch.zeros_like(h_i)
    gate = torch.sigmoid(block.lin_ih(msg) + block.lin_hh(h_i))
    upd = msg + gate * (block.lin_self(h_i) - msg)
    out = x_i + block.out_proj(upd)
    return out + block.mlp(block.norm2(out))


def _rot(v, r):
    return v @ r


def test_aa_encoder_matches_per_step_brute_force(model: HiVT, data: dict) -> None:
    aa, T = model.local_encoder.aa_encoder, 20
    rot = rotation_matrices(data["rotate_angles"])
    valid = ~data["padding_mask"][:, :T]
    pos = data["positions"][:, :T]
    with torch.no_grad():
        got = aa(data["x"], pos, valid, data["bos_mask"], data["edge_index"],
                 model.local_encoder.drop_edge, rot)
        N = data["x"].shape[0]
        src, dst = data["edge_index"]
        for t in (0, 7, 19):
            for i in range(N):
                c = aa.center_embed(data["x"][i, t] @ rot[i])
                if data["bos_mask"][i, t]:
                    c = aa.bos_token[t]
                h = aa.norm1(c)
                js = [int(j) for j, k in zip(src, dst)
                      if int(k) == i and valid[j, t] and valid[i, t]
                      and float(torch.linalg.vector_norm(pos[j, t] - pos[i, t])) < 50]
                if js:
                    jj = torch.tensor(js)
                    nbr = aa.nbr_embed([data["x"][jj, t] @ rot[i],
                                        (pos[jj, t] - pos[i, t]) @ rot[i]])
                    keys, values = aa.lin_k(nbr), aa.lin_v(nbr)
                else:
                    keys = values = torch.zeros(0, 64)
                want = _attend_one(aa, aa.lin_q(h), keys, values, h, c)
                torch.testing.assert_close(got[t, i], want, atol=2e-5, rtol=1e-4)


def test_al_encoder_matches_per_agent_brute_force(model: HiVT, data: dict) -> None:
    al = model.local_encoder.al_encoder
    gen = torch.Generator().manual_seed(5)
    N, L = data["x"].shape[0], data["lane_vectors"].shape[0]
    actors = torch.randn(N, 64, generator=gen)
    attrs = [torch.randint(0, n, (L,), generator=gen) for n in (2, 3, 2)]
    rot = rotation_matrices(data["rotate_angles"])
    la, lv = data["lane_actor_index"], data["lane_actor_vectors"]
    with torch.no_grad():
        got = al(data["lane_vectors"], actors, la, lv, *attrs, rot)
        for i in range(N):
            sel = la[1] == i
            lanes = la[0, sel]
            h = al.norm1(actors[i])
            cat = [al.is_intersection_embed[attrs[0][lanes]],
                   al.turn_direction_embed[attrs[1][lanes]],
                   al.traffic_control_embed[attrs[2][lanes]]]
            nbr = al.lane_embed([data["lane_vectors"][lanes] @ rot[i], lv[sel] @ rot[i]], cat)
            want = _attend_one(al, al.lin_q(h), al.lin_k(nbr), al.lin_v(nbr), h, actors[i])
            torch.testing.assert_close(got[i], want, atol=2e-5, rtol=1e-4)


def test_global_interactor_matches_brute_force(model: HiVT, data: dict) -> None:
    gi = model.global_interactor
    gen = torch.Generator().manual_seed(6)
    N = data["x"].shape[0]
    local = torch.randn(N, 64, generator=gen)
    rot = rotation_matrices(data["rotate_angles"])
    now = ~data["padding_mask"][:, 19]
    p, ang = data["positions"][:, 19], data["rotate_angles"]
    with torch.no_grad():
        got = gi(data, local, rot)  # [M,N,D]
        x = local
        src, dst = data["edge_index"]
        for layer in gi.global_interactor_layers:
            h = layer.norm1(x)
            new = []
            for i in range(N):
                js = torch.tensor([int(j) for j, k in zip(src, dst)
                                   if int(k) == i and now[j] and now[i]], dtype=torch.long)
                rel = (p[js] - p[i]) @ rot[i]
                dth = ang[js] - ang[i]
                e = gi.rel_embed([rel, torch.stack((dth.cos(), dth.sin()), -1)])
                keys = layer.lin_k_node(h[js]) + layer.lin_k_edge(e)
                values = layer.lin_v_node(h[js]) + layer.lin_v_edge(e)
                new.append(_attend_one(layer, layer.lin_q_node(h[i]), keys, values, h[i], x[i]))
            x = torch.stack(new)
        want = gi.multihead_proj(gi.norm(x)).view(N, 6, 64).transpose(0, 1)
    torch.testing.assert_close(got, want, atol=2e-5, rtol=1e-4)


def test_temporal_encoder_matches_multihead_attention_reference(model: HiVT) -> None:
    te = model.local_encoder.temporal_encoder
    gen = torch.Generator().manual_seed(7)
    x = torch.randn(20, 9, 64, generator=gen)
    pad = torch.rand(9, 20, generator=gen) < 0.3
    with torch.no_grad():
        got = te(x, pad)
        s = torch.where(pad.t().unsqueeze(-1), te.padding_token, x)
        s = torch.cat((s, te.cls_token.expand(-1, 9, -1)), 0) + te.pos_embed
        for layer in te.transformer_encoder.layers:
            mha = torch.nn.MultiheadAttention(64, 8)
            mha.load_state_dict(layer.self_attn.state_dict())
            mha.eval()
            a = layer.norm1(s)
            s = s + mha(a, a, a, attn_mask=te.attn_mask, need_weights=False)[0]
            s = s + layer.linear2(F.relu(layer.linear1(layer.norm2(s))))
        want = te.transformer_encoder.norm(s[-1])
    torch.testing.assert_close(got, want, atol=2e-5, rtol=1e-4)


# --- whole-model properties --------------------------------------------------------------------
def _rigid(d: dict, angle: float, shift) -> dict:
    """HiVT inputs of the same scenes rotated by ``angle`` and translated by ``shift``."""
    R = rotation_matrices(torch.tensor(angle))
    out = dict(d)
    pos = d["positions"] @ R.T + torch.tensor(shift)
    out["positions"] = torch.where(d["padding_mask"].unsqueeze(-1), torch.zeros_like(pos), pos)
    for k in ("x", "y", "lane_vectors", "lane_actor_vectors"):
        out[k] = d[k] @ R.T
    out["rotate_angles"] = d["rotate_angles"] + angle
    return out


def test_outputs_invariant_to_rotating_and_translating_the_scene(model: HiVT, data: dict) -> None:
    with torch.no_grad():
        y0, p0 = model(data)
        y1, p1 = model(_rigid(data, 1.1, (300.0, -20.0)))
    torch.testing.assert_close(y1, y0, atol=2e-4, rtol=1e-4)
    torch.testing.assert_close(p1, p0, atol=2e-4, rtol=1e-4)


def test_outputs_equivariant_to_permuting_agents(model: HiVT, data: dict) -> None:
    N = data["x"].shape[0]
    perm = torch.randperm(N, generator=torch.Generator().manual_seed(1))
    inv = torch.argsort(perm)
    d = dict(data)
    for k in ("x", "positions", "y", "padding_mask", "bos_mask", "rotate_angles"):
        d[k] = data[k][perm]
    d["edge_index"] = inv[data["edge_index"]]
    la = data["lane_actor_index"].clone()
    la[1] = inv[la[1]]
    d["lane_actor_index"] = la
    with torch.no_grad():
        y0, p0 = model(data)
        y1, p1 = model(d)
    torch.testing.assert_close(y1, y0[:, perm], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(p1, p0[perm], atol=1e-5, rtol=1e-5)


def test_batched_scenes_equal_scenes_alone(model: HiVT) -> None:
    a, b = build_scene(synthetic_scene(3, n_agents=6)), build_scene(synthetic_scene(4, n_agents=9))
    with torch.no_grad():
        yb, pb = model(collate_inputs([a, b]))
        ya, pa = model(a)
        y2, p2 = model(b)
    torch.testing.assert_close(yb, torch.cat((ya, y2), 1), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(pb, torch.cat((pa, p2)), atol=1e-5, rtol=1e-5)


def test_forward_does_not_touch_its_input_and_is_deterministic(model: HiVT, data: dict) -> None:
    before = {k: v.clone() for k, v in data.items() if isinstance(v, torch.Tensor)}
    with torch.no_grad():
        y0, p0 = model(data)
        y1, p1 = model(data)
    assert set(before) <= set(data)
    assert all(torch.equal(data[k], v) for k, v in before.items())
    assert torch.equal(y0, y1) and torch.equal(p0, p1)
    assert y0.shape == (6, data["x"].shape[0], 30, 4) and p0.shape == (data["x"].shape[0], 6)
    assert bool((y0[..., 2:] > 0).all())


def test_test_split_inputs_without_y_run(model: HiVT, data: dict) -> None:
    """The official forward fails when ``y`` is None (the test split); the port does not."""
    with torch.no_grad():
        y_none, _ = model({**data, "y": None})
        y_gone, _ = model({k: v for k, v in data.items() if k != "y"})
        y_full, _ = model(data)
    assert torch.equal(y_none, y_full) and torch.equal(y_gone, y_full)


def test_attribute_style_input_gives_the_same_output(model: HiVT, data: dict) -> None:
    class Obj:
        pass

    obj = Obj()
    for k, v in data.items():
        setattr(obj, k, v)
    with torch.no_grad():
        torch.testing.assert_close(model(obj)[0], model(data)[0], atol=0, rtol=0)


def test_no_map_and_single_agent_scenes_run(model: HiVT) -> None:
    d = build_scene(synthetic_scene(5, n_agents=1, with_map=False))
    assert d["lane_vectors"].shape == (0, 2) and d["edge_index"].shape == (2, 0)
    with torch.no_grad():
        y, pi = model(d)
    assert y.shape == (6, 1, 30, 4) and bool(torch.isfinite(y).all() and torch.isfinite(pi).all())


def test_missing_or_bad_fields_name_the_field(model: HiVT, data: dict) -> None:
    for key, value, pattern in (("x", None, "'x'.*missing"),
                                ("bos_mask", data["bos_mask"].float(), "'bos_mask'.*bool"),
                                ("rotate_angles", data["rotate_angles"][:-1],
                                 "'rotate_angles'.*shape"),
                                ("lane_actor_vectors", None, "'lane_actor_vectors'")):
        bad = dict(data)
        if value is None:
            bad.pop(key)
        else:
            bad[key] = value
        with pytest.raises(ValueError, match=pattern):
            model(bad)
    bad = dict(data)
    bad["edge_index"] = data["edge_index"] + 1000
    with pytest.raises(ValueError, match="edge_index.*agent indices"):
        model(bad)


def test_rotate_false_variant_builds_and_runs(data: dict) -> None:
    m = HiVT(rotate=False).eval()
    assert "global_interactor.rel_embed.embed.0.weight" in m.state_dict()
    with torch.no_grad():
        y, _ = m(data)
    assert bool(torch.isfinite(y).all())


# --- loss ---------------------------------------------------------------------------------------
def test_hivt_loss_matches_hand_computation() -> None:
    gen = torch.Generator().manual_seed(0)
    M, N, H = 3, 4, 5
    y_hat = torch.randn(M, N, H, 4, generator=gen)
    y_hat[..., 2:] = y_hat[..., 2:].abs() + 0.1
    y = torch.randn(N, H, 2, generator=gen)
    pi = torch.randn(N, M, generator=gen)
    mask = torch.rand(N, H, generator=gen) > 0.3
    mask[3] = False  # an agent with no observed future
    out = hivt_loss(y_hat, pi, y, mask)
    nll, ce, n_el, n_rows = 0.0, 0.0, 0, 0
    for n in range(N):
        if not mask[n].any():
            continue
        err = [float(sum(torch.linalg.vector_norm(y_hat[m, n, h, :2] - y[n, h])
                         for h in range(H) if mask[n, h])) for m in range(M)]
        best = min(range(M), key=lambda m: err[m])
        for h in range(H):
            if mask[n, h]:
                loc, sc = y_hat[best, n, h, :2], y_hat[best, n, h, 2:]
                nll += float((torch.log(2 * sc) + (y[n, h] - loc).abs() / sc).sum())
                n_el += 2
        steps = int(mask[n].sum())
        soft = torch.softmax(-torch.tensor(err) / steps, 0)
        ce += float(-(soft * torch.log_softmax(pi[n], 0)).sum())
        n_rows += 1
    assert math.isclose(float(out["reg"]), nll / n_el, rel_tol=1e-5)
    assert math.isclose(float(out["cls"]), ce / n_rows, rel_tol=1e-5)
    assert math.isclose(float(out["total"]), nll / n_el + ce / n_rows, rel_tol=1e-5)


def test_training_loss_rotates_a_copy_of_y_and_backpropagates(data: dict) -> None:
    m = HiVT().train()
    y_before = data["y"].clone()
    y_hat, pi = m(data)
    loss = hivt_training_loss(data, y_hat, pi)
    assert torch.equal(data["y"], y_before)
    loss["total"].backward()
    assert all(p.grad is not None for n, p in m.named_parameters()
               if "turn_direction" not in n and "is_intersection" not in n and "traffic" not in n)
    rot = rotation_matrices(data["rotate_angles"])
    want = hivt_loss(y_hat, pi, torch.bmm(data["y"], rot), ~data["padding_mask"][:, 20:])
    assert torch.equal(loss["total"], want["total"])


# --- weight files -------------------------------------------------------------------------------
def test_safetensors_round_trip(tmp_path: Path, data: dict) -> None:
    torch.manual_seed(2)
    m = HiVT(embed_dim=128).eval()
    path = save_safetensors(m, tmp_path / "hivt.safetensors")
    assert path.is_file() and (tmp_path / "hivt.json").is_file()
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]
    back = load_safetensors(path).eval()
    assert back.config == m.config
    with torch.no_grad():
        assert torch.equal(back(data)[0], m(data)[0])
    (tmp_path / "hivt.json").unlink()  # the config also lives in the safetensors metadata
    assert load_safetensors(path).config == m.config


def _lightning_ckpt(model: HiVT, **extra) -> dict:
    return {"epoch": 63, "global_step": 411903, "pytorch-lightning_version": "1.5.2",
            "state_dict": model.state_dict(),
            "hyper_parameters": {**model.config.to_dict(), "lr": 5e-4, "weight_decay": 1e-4,
                                 "T_max": 64, "root": "/data", "train_batch_size": 32},
            "callbacks": {"ModelCheckpoint{'monitor': 'val_minFDE'}":
                          {"best_model_score": torch.tensor(1.0)}},
            "optimizer_states": [{"state": {}, "param_groups": [{"lr": 5e-4}]}],
            "lr_schedulers": [{"T_max": 64, "base_lrs": [5e-4]}], **extra}


def test_load_official_checkpoint_strict(tmp_path: Path, data: dict) -> None:
    torch.manual_seed(4)
    src = HiVT(embed_dim=128, local_radius=40.0)
    torch.save(_lightning_ckpt(src), tmp_path / "epoch=63.ckpt")
    m = load_official_checkpoint(tmp_path / "epoch=63.ckpt")
    assert m.config == src.config and not m.training
    assert m.checkpoint_info["epoch"] == 63
    assert all(torch.equal(a, b)
               for a, b in zip(m.state_dict().values(), src.state_dict().values()))
    # a bare state dict (no Lightning wrapper) with a 'model.' prefix also loads
    torch.save({"model." + k: v for k, v in src.state_dict().items()}, tmp_path / "bare.pt")
    assert load_official_checkpoint(tmp_path / "bare.pt").config.embed_dim == 128


class Malicious:
    def __reduce__(self):
        return (print, ("this must never run",))


def test_checkpoint_needing_a_custom_global_is_refused(tmp_path: Path, capsys) -> None:
    bad = _lightning_ckpt(HiVT(), hyper_parameters=Malicious())
    torch.save(bad, tmp_path / "evil.ckpt")
    with pytest.raises(CheckpointError, match=r"evil\.ckpt.*builtins\.print"):
        load_official_checkpoint(tmp_path / "evil.ckpt")
    assert "must never run" not in capsys.readouterr().out


def test_checkpoint_mismatches_give_clear_errors(tmp_path: Path) -> None:
    m = HiVT()
    ck = _lightning_ckpt(m)
    ck["hyper_parameters"]["embed_dim"] = 128
    torch.save(ck, tmp_path / "a.ckpt")
    with pytest.raises(CheckpointError, match="embed_dim"):
        load_official_checkpoint(tmp_path / "a.ckpt")
    ck = _lightning_ckpt(m)
    ck["state_dict"] = {k: v for k, v in ck["state_dict"].items() if "aggr_embed.0" not in k}
    torch.save(ck, tmp_path / "b.ckpt")
    with pytest.raises(CheckpointError, match="not a HiVT state dict"):
        load_official_checkpoint(tmp_path / "b.ckpt")
    with pytest.raises(FileNotFoundError, match="nope.ckpt"):
        load_official_checkpoint(tmp_path / "nope.ckpt")


def test_config_from_state_dict_reads_the_shapes() -> None:
    cfg = HiVTConfig(embed_dim=32, num_modes=4, future_steps=12, historical_steps=8,
                     num_temporal_layers=2, num_global_layers=1, num_heads=4)
    sd = HiVT(cfg).state_dict()
    got = config_from_state_dict(sd, {"num_heads": 4})
    assert got == cfg
