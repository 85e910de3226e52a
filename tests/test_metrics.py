"""Tests for trnet.metrics: hand-computed cases, tie rules, masks, streaming and a brute-force
pure-python reference of both conventions (see docs/metrics.md for the definitions)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from trnet.evaluation.metrics import (
    ForecastMetrics,
    evaluate,
    evaluate_many,
    paired_bootstrap,
    per_sample,
)

KEYS = ("minADE", "minFDE", "MR", "brier_minFDE")


def t(x) -> torch.Tensor:
    return torch.tensor(x, dtype=torch.float64)


def assert_metrics(result: dict, expected: dict) -> None:
    for key, value in expected.items():
        assert result[key] == pytest.approx(value, abs=1e-12), key


# --- a hand-computed case ------------------------------------------------------------------
# future: (0,0) -> (10,0). Distances per step use 3-4-5 triangles:
#   mode 0: (0,0),(13,4)  d = [0, 5]  ADE 2.5  FDE 5  max 5   score 0.2
#   mode 1: (3,4),(10,1)  d = [5, 1]  ADE 3.0  FDE 1  max 5   score 0.3
#   mode 2: (0,1),(10,3)  d = [1, 3]  ADE 2.0  FDE 3  max 3   score 0.5
# The scores are deliberately in ascending order, so the top-k selection has to sort them.
FUTURE = t([[[0, 0], [10, 0]]])
TRAJ = t([[[[0, 0], [13, 4]], [[3, 4], [10, 1]], [[0, 1], [10, 3]]]])
SCORES = t([[0.2, 0.3, 0.5]])


def test_hand_argoverse_k3():
    # best FDE is mode 1 (1 m); minADE is *its* ADE (3), not the smallest ADE (2).
    # brier = 1 + (1 - 0.3)^2 = 1.49; 1 m is not a miss.
    r = evaluate(TRAJ, SCORES, FUTURE, k=3, convention="argoverse")
    assert_metrics(r, {"minADE": 3.0, "minFDE": 1.0, "MR": 0.0, "brier_minFDE": 1.49})
    assert r["num_samples"] == 1 and r["num_skipped"] == 0


def test_hand_nuscenes_k3():
    # minADE = min(2.5, 3, 2) = 2 (mode 2) and minFDE = 1 (mode 1), taken independently.
    # Every mode's max pointwise error (5, 5, 3) is >= 2: a miss, although argoverse says hit.
    r = evaluate(TRAJ, SCORES, FUTURE, k=3, convention="nuscenes")
    assert_metrics(r, {"minADE": 2.0, "minFDE": 1.0, "MR": 1.0, "brier_minFDE": 1.49})


def test_hand_k2_renormalises_brier():
    # top-2 by score: mode 2 (0.5), mode 1 (0.3); renormalised 0.625, 0.375.
    # best FDE among them is mode 1: brier = 1 + (1 - 0.375)^2 = 1.390625
    # (without renormalisation it would be 1 + 0.7^2 = 1.49).
    r = evaluate(TRAJ, SCORES, FUTURE, k=2)
    assert_metrics(r, {"minADE": 3.0, "minFDE": 1.0, "MR": 0.0, "brier_minFDE": 1.390625})
    # Scaling all scores does not change anything: only the renormalised values count.
    assert evaluate(TRAJ, SCORES * 7.0, FUTURE, k=2) == r
    n = evaluate(TRAJ, SCORES, FUTURE, k=2, convention="nuscenes")
    assert_metrics(n, {"minADE": 2.0, "minFDE": 1.0, "MR": 1.0, "brier_minFDE": 1.390625})


def test_hand_k1():
    # only mode 2 (p renormalised to 1): ADE 2, FDE 3 > 2 m -> miss in both conventions.
    for conv in ("argoverse", "nuscenes"):
        r = evaluate(TRAJ, SCORES, FUTURE, k=1, convention=conv)
        assert_metrics(r, {"minADE": 2.0, "minFDE": 3.0, "MR": 1.0, "brier_minFDE": 3.0})


def test_k_larger_than_m_uses_all_modes():
    for conv in ("argoverse", "nuscenes"):
        assert evaluate(TRAJ, SCORES, FUTURE, k=6, convention=conv) == evaluate(
            TRAJ, SCORES, FUTURE, k=3, convention=conv)


def test_two_samples_average():
    # sample 0 is the case above (k=3 argoverse: 3, 1, hit, 1.49); sample 1 has one mode at
    # a constant 4 m offset: ADE 4, FDE 4, miss, p = 1 -> brier 4.
    traj = torch.cat([TRAJ, t([[[[4, 0], [14, 0]]] * 3])])
    future = torch.cat([FUTURE, FUTURE])
    scores = torch.cat([SCORES, t([[1.0, 0.0, 0.0]])])
    r = evaluate(traj, scores, future, k=3)
    assert_metrics(r, {"minADE": 3.5, "minFDE": 2.5, "MR": 0.5, "brier_minFDE": 2.745})
    assert r["num_samples"] == 2
    # mode 0 is first in score order; the two others tie with it on FDE and have p = 0.
    assert per_sample(traj, scores, future, k=3).best_mode.tolist() == [1, 0]


# --- ties ----------------------------------------------------------------------------------
# future at (0,0) twice. mode 0: (1,0),(1,0): ADE 1, FDE 1; mode 1: (3,0),(0,1): ADE 2, FDE 1.
TIE_FUT = t([[[0, 0], [0, 0]]])
TIE_TRAJ = t([[[[1, 0], [1, 0]], [[3, 0], [0, 1]]]])


@pytest.mark.parametrize("scores, best, min_ade", [
    ([0.3, 0.7], 1, 2.0),  # equal FDE: the first in score order (mode 1) wins
    ([0.7, 0.3], 0, 1.0),
    ([0.5, 0.5], 0, 1.0),  # equal FDE and equal score: input order (stable sort)
])
def test_fde_tie_goes_to_first_in_score_order(scores, best, min_ade):
    ps = per_sample(TIE_TRAJ, t([scores]), TIE_FUT, k=2)
    assert ps.best_mode.tolist() == [best]
    assert ps.min_ade.tolist() == [min_ade]
    # brier = 1 + (1 - p_best)^2
    assert ps.brier_fde.tolist() == [pytest.approx(1 + (1 - scores[best]) ** 2)]


def test_score_tie_at_the_top_k_boundary():
    # mode 0 FDE 1, mode 1 FDE 5, equal scores, k=1. argoverse-api's stable sort keeps input
    # order (mode 0); the devkit's flipped ascending sort gives reverse input order (mode 1).
    fut = t([[[0, 0]]])
    traj = t([[[[1, 0]], [[3, 4]]]])
    scores = t([[0.5, 0.5]])
    assert evaluate(traj, scores, fut, k=1, convention="argoverse")["minFDE"] == 1.0
    assert evaluate(traj, scores, fut, k=1, convention="nuscenes")["minFDE"] == 5.0


def test_miss_threshold_boundaries():
    # One mode, exactly 2 m off at every step. argoverse: FDE > 2 is a miss, so 2.0 is a hit.
    # nuScenes devkit: max distance >= 2 is a miss, so 2.0 is a miss.
    fut = t([[[0, 0], [5, 0]]])
    traj = t([[[[2, 0], [5, 2]]]])
    assert evaluate(traj, t([[1.0]]), fut, k=1)["MR"] == 0.0
    assert evaluate(traj, t([[1.0]]), fut, k=1, convention="nuscenes")["MR"] == 1.0
    # A mode that ends on the ground truth but strays 3 m mid-way: argoverse hit, nuScenes miss.
    traj = t([[[[3, 0], [5, 0]]]])
    assert evaluate(traj, t([[1.0]]), fut, k=1)["MR"] == 0.0
    assert evaluate(traj, t([[1.0]]), fut, k=1, convention="nuscenes")["MR"] == 1.0
    assert evaluate(traj, t([[1.0]]), fut, k=1, convention="nuscenes",
                    miss_threshold=3.5)["MR"] == 0


# --- future_mask ---------------------------------------------------------------------------
def test_mask_hand_computed():
    # future (0,0),(10,0),(20,0), one mode at (0,3),(14,3),(99,99).
    # d = [3, 5, ~]; with mask [T,T,F]: ADE 4, FDE 5 (last valid step).
    # with mask [T,F,T] and the last point at (20,4): d = [3, ~, 4]: ADE 3.5, FDE 4.
    fut = t([[[0, 0], [10, 0], [20, 0]], [[0, 0], [10, 0], [20, 0]]])
    traj = t([[[[0, 3], [14, 3], [99, 99]]], [[[0, 3], [14, 3], [20, 4]]]])
    mask = torch.tensor([[True, True, False], [True, False, True]])
    ps = per_sample(traj, t([[1.0], [1.0]]), fut, mask, k=1)
    assert ps.min_ade.tolist() == [4.0, 3.5]
    assert ps.min_fde.tolist() == [5.0, 4.0]
    # nuScenes miss uses the max over valid steps only: 5 and 4.
    ps = per_sample(traj, t([[1.0], [1.0]]), fut, mask, k=1, convention="nuscenes",
                    miss_threshold=4.5)
    assert ps.miss.tolist() == [True, False]


def test_mask_skips_empty_samples_and_ignores_nan_padding():
    fut = torch.cat([FUTURE, torch.full((1, 2, 2), float("nan"))])
    traj = torch.cat([TRAJ, TRAJ])
    scores = torch.cat([SCORES, SCORES])
    mask = torch.tensor([[True, True], [False, False]])
    r = evaluate(traj, scores, fut, mask, k=3)
    assert r == {**evaluate(TRAJ, SCORES, FUTURE, k=3), "num_skipped": 1}
    assert r["num_samples"] == 1
    assert per_sample(traj, scores, fut, mask, k=3).index.tolist() == [0]
    assert per_sample(traj.flip(0), scores, fut.flip(0), mask.flip(0), k=3).index.tolist() == [1]
    # every sample skipped: NaN metrics, nothing hidden
    r = evaluate(TRAJ, SCORES, FUTURE, torch.zeros(1, 2, dtype=torch.bool))
    assert r["num_samples"] == 0 and r["num_skipped"] == 1
    assert all(math.isnan(r[key]) for key in KEYS)


def test_full_mask_equals_no_mask():
    g = torch.Generator().manual_seed(0)
    traj, scores, fut = torch.randn(20, 6, 8, 2, generator=g), torch.rand(20, 6, generator=g), \
        torch.randn(20, 8, 2, generator=g)
    for conv in ("argoverse", "nuscenes"):
        assert evaluate(traj, scores, fut, torch.ones(20, 8, dtype=torch.bool),
                        convention=conv) == evaluate(traj, scores, fut, convention=conv)


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 8), st.integers(0, 2**31 - 1))
def test_prefix_mask_equals_truncation(length, seed):
    g = torch.Generator().manual_seed(seed)
    traj, scores, fut = torch.randn(7, 5, 8, 2, generator=g), torch.rand(7, 5, generator=g), \
        torch.randn(7, 8, 2, generator=g)
    mask = torch.zeros(7, 8, dtype=torch.bool)
    mask[:, :length] = True
    fut[:, length:] = float("nan")  # padding must never leak in
    for conv in ("argoverse", "nuscenes"):
        assert evaluate(traj, scores, fut, mask, k=3, convention=conv) == evaluate(
            traj[:, :, :length], scores, fut[:, :length], k=3, convention=conv)


# --- brute-force reference -----------------------------------------------------------------
def reference(traj, scores, fut, mask, k, thr, convention):
    """Pure-python loops over the definitions in docs/metrics.md."""
    ade_l, fde_l, miss_l, brier_l, skipped = [], [], [], [], 0
    for s in range(len(traj)):
        steps = [i for i in range(len(fut[s])) if mask[s][i]]
        if not steps:
            skipped += 1
            continue
        modes = list(range(len(scores[s])))
        if convention == "argoverse":  # descending score, ties in input order
            modes.sort(key=lambda m: -scores[s][m])
        else:  # descending score, ties in reverse input order
            modes = sorted(modes, key=lambda m: (scores[s][m], m), reverse=True)
        top = modes[:min(k, len(modes))]
        total = 0.0
        for m in top:
            total += scores[s][m]
        errs = []
        for m in top:
            d = [math.sqrt((traj[s][m][i][0] - fut[s][i][0]) ** 2
                           + (traj[s][m][i][1] - fut[s][i][1]) ** 2) for i in steps]
            errs.append((sum(d) / len(d), d[-1], max(d), scores[s][m] / total))
        best = 0
        for j in range(len(errs)):
            if errs[j][1] < errs[best][1]:
                best = j
        fde = errs[best][1]
        brier_l.append(fde + (1 - errs[best][3]) ** 2)
        fde_l.append(fde)
        if convention == "argoverse":
            ade_l.append(errs[best][0])
            miss_l.append(fde > thr)
        else:
            ade_l.append(min(e[0] for e in errs))
            miss_l.append(all(e[2] >= thr for e in errs))
    n = len(ade_l)
    mean = (lambda v: sum(v) / n) if n else (lambda v: math.nan)
    return {"minADE": mean(ade_l), "minFDE": mean(fde_l), "MR": mean(miss_l),
            "brier_minFDE": mean(brier_l), "num_samples": n, "num_skipped": skipped}


@st.composite
def cases(draw):
    """Small inputs on a coarse grid so that FDE ties, score ties and exact threshold
    distances are common."""
    S, M, F = draw(st.integers(1, 5)), draw(st.integers(1, 6)), draw(st.integers(1, 5))
    coord = st.integers(-6, 6).map(lambda v: v / 2)
    traj = draw(st.lists(st.lists(st.lists(st.tuples(coord, coord), min_size=F, max_size=F),
                                  min_size=M, max_size=M), min_size=S, max_size=S))
    fut = draw(st.lists(st.lists(st.tuples(coord, coord), min_size=F, max_size=F),
                        min_size=S, max_size=S))
    scores = draw(st.lists(st.lists(st.sampled_from([0.0, 0.5, 1.0, 2.0, 3.0]), min_size=M,
                                    max_size=M).filter(lambda r: max(r) > 0),
                           min_size=S, max_size=S))
    mask = draw(st.lists(st.lists(st.booleans(), min_size=F, max_size=F), min_size=S,
                         max_size=S))
    k = draw(st.integers(1, 7))
    thr = draw(st.sampled_from([0.5, 1.0, 2.0, 2.5]))
    return traj, scores, fut, mask, k, thr


@settings(max_examples=200, deadline=None)
@given(cases(), st.sampled_from(["argoverse", "nuscenes"]), st.booleans())
def test_vectorised_matches_reference(case, convention, as_numpy):
    traj, scores, fut, mask, k, thr = case
    conv = np.asarray if as_numpy else t
    out = evaluate(conv(traj), conv(scores), conv(fut),
                   np.asarray(mask) if as_numpy else torch.tensor(mask), k=k,
                   miss_threshold=thr, convention=convention)
    ref = reference(traj, scores, fut, mask, k, thr, convention)
    assert out["num_samples"] == ref["num_samples"]
    assert out["num_skipped"] == ref["num_skipped"]
    for key in KEYS:
        if math.isnan(ref[key]):
            assert math.isnan(out[key])
        else:
            assert out[key] == pytest.approx(ref[key], rel=1e-12, abs=1e-12), key


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31 - 1), st.sampled_from(["argoverse", "nuscenes"]))
def test_mode_permutation_invariance(seed, convention):
    # With distinct scores, the order in which modes are listed cannot matter.
    g = torch.Generator().manual_seed(seed)
    traj, fut = torch.randn(6, 7, 5, 2, generator=g), torch.randn(6, 5, 2, generator=g)
    scores = torch.rand(6, 7, generator=g) + 1e-3
    perm = torch.randperm(7, generator=g)
    a = evaluate(traj, scores, fut, k=4, convention=convention)
    b = evaluate(traj[:, perm], scores[:, perm], fut, k=4, convention=convention)
    for key in KEYS:
        assert a[key] == pytest.approx(b[key], rel=1e-13)


# --- streaming -----------------------------------------------------------------------------
@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.lists(st.integers(0, 9), min_size=1, max_size=5),
       st.sampled_from(["argoverse", "nuscenes"]), st.integers(1, 7))
def test_streaming_equals_batch(seed, sizes, convention, k):
    S = sum(sizes)
    g = torch.Generator().manual_seed(seed)
    traj, scores, fut = torch.randn(S, 6, 4, 2, generator=g), torch.rand(S, 6, generator=g), \
        torch.randn(S, 4, 2, generator=g)
    mask = torch.rand(S, 4, generator=g) > 0.3
    metric = ForecastMetrics(k=k, miss_threshold=1.0, convention=convention)
    start = 0
    for n in sizes:
        sl = slice(start, start + n)
        metric.update(traj[sl], scores[sl], fut[sl], mask[sl])
        start += n
    expected = evaluate(traj, scores, fut, mask, k=k, miss_threshold=1.0, convention=convention)
    got = metric.compute()
    assert got.keys() == expected.keys()
    for key, value in expected.items():  # exact: per-sample values are averaged once
        assert got[key] == value or (math.isnan(got[key]) and math.isnan(value)), key
    metric.reset()
    assert metric.num_samples == 0 and metric.compute()["num_samples"] == 0


def test_average_is_correctly_rounded():
    # FDEs 1e16, 1, 1: a running float sum loses both 1s (the spacing of doubles at 1e16 is 2);
    # the exact mean is (1e16 + 2) / 3.
    fut = torch.zeros(3, 1, 2, dtype=torch.float64)
    traj = t([[[[1e16, 0]]], [[[1, 0]]], [[[0, 1]]]])
    assert evaluate(traj, t([[1.0]] * 3), fut, k=1)["minFDE"] == (1e16 + 2) / 3


def test_evaluate_many_equals_evaluate():
    g = torch.Generator().manual_seed(1)
    traj, scores, fut = torch.randn(30, 6, 5, 2, generator=g), torch.rand(30, 6, generator=g), \
        torch.randn(30, 5, 2, generator=g)
    many = evaluate_many(traj, scores, fut, ks=(1, 6), convention="nuscenes")
    assert list(many) == ["k=1", "k=6"]
    for k in (1, 6):
        assert many[f"k={k}"] == evaluate(traj, scores, fut, k=k, convention="nuscenes")


# --- inputs --------------------------------------------------------------------------------
def test_input_kinds_agree():
    ref = evaluate(TRAJ, SCORES, FUTURE, k=2)
    assert evaluate(TRAJ.numpy(), SCORES.numpy(), FUTURE.numpy(), k=2) == ref
    grad = TRAJ.clone().requires_grad_(True)
    assert evaluate(grad, SCORES, FUTURE, k=2) == ref
    # integer coordinates are exact in float32 too
    assert evaluate(TRAJ.float(), SCORES, FUTURE.int(), k=2)["minADE"] == ref["minADE"]
    assert all(isinstance(ref[key], float) for key in KEYS)


@pytest.mark.parametrize("kwargs, match", [
    ({"trajectories": torch.zeros(1, 3, 2)}, r"trajectories: expected shape \[S,M,F,2\]"),
    ({"scores": torch.zeros(1, 2)}, r"scores: expected shape \[S=1,M=3\], got shape \[1, 2\]"),
    ({"future": torch.zeros(1, 3, 2)}, r"future: expected shape \[S=1,F=2,2\], got .*\[1, 3, 2\]"),
    ({"future_mask": torch.ones(1, 3, dtype=torch.bool)},
     r"future_mask: expected shape \[S=1,F=2\]"),
    ({"future_mask": torch.ones(1, 2)}, r"future_mask: expected a bool array"),
    ({"scores": t([[0.5, -0.1, 0.6]])}, r"scores: expected non-negative.*logits"),
    ({"scores": t([[0.0, 0.0, 0.0]])}, r"scores: expected a positive sum over the top 3"),
    ({"scores": t([[0.5, float("nan"), 0.5]])}, r"scores: expected finite values"),
    ({"future": t([[[0, 0], [float("inf"), 0]]])}, r"future: expected finite values"),
    ({"trajectories": [[0.0]]}, r"trajectories: expected a torch.Tensor or numpy.ndarray"),
    ({"k": 0}, r"k: expected an integer >= 1"),
    ({"miss_threshold": -1.0}, r"miss_threshold: expected a finite number"),
    ({"convention": "av2"}, r"convention: expected one of"),
])
def test_bad_inputs_name_the_argument(kwargs, match):
    args = {"trajectories": TRAJ, "scores": SCORES, "future": FUTURE}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        evaluate(**args)


def test_error_indices_refer_to_the_callers_samples():
    # sample 0 is skipped (no valid step); the bad values are in sample 1.
    traj, fut = torch.cat([TRAJ, TRAJ]), torch.cat([FUTURE, FUTURE])
    mask = torch.tensor([[False, False], [True, True]])
    scores = t([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match="zero for sample 1"):
        evaluate(traj, scores, fut, mask)
    scores = t([[float("nan")] * 3, [0.2, -1.0, 0.5]])
    with pytest.raises(ValueError, match=r"1 offending entries, first at index \(1, 1\)"):
        evaluate(traj, scores, fut, mask)


def test_nan_trajectory_at_masked_step_is_allowed():
    traj = TRAJ.clone()
    traj[0, :, 1] = float("nan")
    mask = torch.tensor([[True, False]])
    # only step 0 counts: d = [0, 5, 1] -> best FDE mode 0 (0 m)
    assert evaluate(traj, SCORES, FUTURE, mask, k=3)["minFDE"] == 0.0
    with pytest.raises(ValueError, match="trajectories: expected finite values"):
        evaluate(traj, SCORES, FUTURE, k=3)


def test_forecast_metrics_config_is_validated():
    with pytest.raises(ValueError, match="convention"):
        ForecastMetrics(convention="waymo")
    with pytest.raises(ValueError, match="ks"):
        evaluate_many(TRAJ, SCORES, FUTURE, ks=(6, 6))


# --- paired bootstrap ---------------------------------------------------------------------------
def test_paired_bootstrap_identical_predictors_show_no_change():
    a = torch.rand(50, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    r = paired_bootstrap(a, a.clone(), resamples=500)
    assert r["change"] == 0.0 and r["ci"] == [0.0, 0.0] and r["p_no_gain"] == 1.0


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000), st.floats(0.5, 0.99))
def test_paired_bootstrap_constant_ratio_is_exact(seed, ratio):
    # b = ratio * a in every sample: every resample gives the same relative change
    a = torch.rand(30, generator=torch.Generator().manual_seed(seed), dtype=torch.float64) + 0.1
    r = paired_bootstrap(a, a * ratio, resamples=300, seed=seed)
    assert r["change"] == pytest.approx(ratio - 1, abs=1e-12)
    # each resample's mean(b - a) / full mean(a) brackets the full-sample change
    assert r["ci"][0] <= r["change"] + 1e-12 and r["ci"][1] >= r["change"] - 1e-12
    assert r["ci"][1] < 0 and r["p_no_gain"] == 0.0


def test_paired_bootstrap_hand_computed_two_samples():
    # a = [1, 3], b = [1, 1]: resampled mean(b - a) is 0 (both picks sample 0, p = 1/4),
    # -1 (one of each, p = 1/2) or -2 (both sample 1, p = 1/4); mean(a) = 2
    r = paired_bootstrap(np.array([1.0, 3.0]), np.array([1.0, 1.0]), resamples=40_000, seed=3)
    assert r["change"] == -0.5
    assert r["ci"] == [-1.0, 0.0]
    assert r["p_no_gain"] == pytest.approx(0.25, abs=0.01)
    misses = paired_bootstrap(torch.tensor([True, False]), torch.tensor([False, False]),
                              resamples=100)
    assert misses["change"] == -1.0  # bools count as 0/1


@pytest.mark.parametrize("kwargs, match", [
    ({"a": torch.ones(3), "b": torch.ones(4)}, "same length"),
    ({"a": torch.ones(0), "b": torch.ones(0)}, "non-empty"),
    ({"a": torch.ones(2, 2), "b": torch.ones(2, 2)}, "1-D"),
    ({"a": torch.tensor([1.0, float("nan")]), "b": torch.ones(2)}, "^a: expected finite"),
    ({"a": torch.ones(2), "b": torch.ones(2), "resamples": 0}, "resamples"),
    ({"a": torch.ones(2), "b": torch.ones(2), "level": 1.0}, "level"),
])
def test_paired_bootstrap_bad_inputs(kwargs, match):
    with pytest.raises(ValueError, match=match):
        paired_bootstrap(**kwargs)


def test_forecast_metrics_samples_match_per_sample():
    g = torch.Generator().manual_seed(2)
    traj, scores = torch.randn(7, 3, 5, 2, generator=g), torch.rand(7, 3, generator=g)
    fut = torch.randn(7, 5, 2, generator=g)
    m = ForecastMetrics(k=2)
    m.update(traj[:3], scores[:3], fut[:3])
    m.update(traj[3:], scores[3:], fut[3:])
    ref = per_sample(traj, scores, fut, k=2)
    s = m.samples()
    assert torch.equal(s["minFDE"], ref.min_fde) and torch.equal(s["MR"], ref.miss.double())
    assert torch.equal(s["minADE"], ref.min_ade) and torch.equal(s["brier_minFDE"], ref.brier_fde)
    assert ForecastMetrics().samples()["minFDE"].numel() == 0
