"""Tests of MRSA (gamead/planning/sparse_attention.py)."""

from __future__ import annotations

import itertools

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from gamead.config import MRSAConfig
from gamead.planning.sparse_attention import (
    MinimaxRiskSparseAttention,
    PlainCrossAttention,
    attention_mass_on_top_risk,
    minmax_normalise,
    normalise_risk,
    select_top_m,
)

C = 32


def _inputs(seed: int, b: int = 2, p: int = 5, n: int = 10, valid: float = 0.7):
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(b, p, C, generator=g)
    k = torch.randn(b, n, C, generator=g)
    v = torch.randn(b, n, C, generator=g)
    r = torch.rand(b, p, n, generator=g)
    mask = torch.rand(b, n, generator=g) < valid
    return q, k, v, r, mask


def _pair(top_m: int, beta: float = 0.0) -> tuple[MinimaxRiskSparseAttention, PlainCrossAttention]:
    torch.manual_seed(0)
    cfg = MRSAConfig(top_m=top_m, beta=beta)
    mrsa, plain = MinimaxRiskSparseAttention(cfg, C, 4, 512), PlainCrossAttention(C, 4, 512)
    plain.load_state_dict(mrsa.state_dict())
    return mrsa, plain


@pytest.mark.parametrize("top_m", [10, 12, 64])
def test_special_case_equals_plain_cross_attention(top_m: int) -> None:
    mrsa, plain = _pair(top_m, beta=0.0)
    for seed in range(3):
        q, k, v, r, mask = _inputs(seed)
        out_m, attn_m = mrsa(q, k, v, r, mask)
        out_p, attn_p = plain(q, k, v, r, mask)
        assert torch.allclose(out_m, out_p, atol=1e-6, rtol=0)
        assert torch.allclose(attn_m, attn_p, atol=1e-6, rtol=0)


def test_special_case_fails_when_beta_or_sparsity_is_on() -> None:
    q, k, v, r, mask = _inputs(1, valid=1.0)
    out_p, _ = _pair(10)[1](q, k, v, r, mask)
    out_beta, _ = _pair(10, beta=2.0)[0](q, k, v, r, mask)
    out_sparse, _ = _pair(3)[0](q, k, v, r, mask)
    assert not torch.allclose(out_beta, out_p, atol=1e-4)
    assert not torch.allclose(out_sparse, out_p, atol=1e-4)


def test_plain_attention_rows_and_padding() -> None:
    q, k, v, r, mask = _inputs(2)
    _, attn = _pair(4)[1](q, k, v, r, mask)
    assert torch.all(attn[~mask[:, None, :].expand_as(attn)] == 0)
    torch.testing.assert_close(attn.sum(-1), torch.ones(2, 5))


def test_zero_agents_and_all_padded() -> None:
    mrsa, plain = _pair(4, beta=2.0)
    q, k, v, r, mask = _inputs(3)
    for module in (mrsa, plain):
        out, attn = module(q, k[:, :0], v[:, :0], r[..., :0], mask[:, :0])
        assert out.shape == (2, 5, C) and attn.shape == (2, 5, 0) and torch.isfinite(out).all()
        q_grad = q.clone().requires_grad_(True)
        out, attn = module(q_grad, k, v, r, torch.zeros_like(mask))
        assert torch.isfinite(out).all() and torch.all(attn == 0)
        out.sum().backward()
        assert torch.isfinite(q_grad.grad).all()


def test_fewer_agents_than_m() -> None:
    mrsa, _ = _pair(8, beta=2.0)
    q, k, v, r, _ = _inputs(4, n=10)
    mask = torch.zeros(2, 10, dtype=torch.bool)
    mask[0, [1, 5, 7]] = True
    mask[1, [0]] = True
    out, attn = mrsa(q, k, v, r, mask)
    assert torch.isfinite(out).all()
    torch.testing.assert_close(attn.sum(-1), torch.ones(2, 5))
    assert torch.all(attn[~mask[:, None, :].expand_as(attn)] == 0)
    torch.testing.assert_close(attn[1, :, 0], torch.ones(5))


def test_all_equal_risks_give_no_prior() -> None:
    mrsa, _ = _pair(4, beta=5.0)
    no_prior, _ = _pair(4, beta=0.0)
    q, k, v, _, mask = _inputs(5, valid=1.0)
    r = torch.full((2, 5, 10), 0.3)
    out, attn = mrsa(q, k, v, r, mask)
    ref, ref_attn = no_prior(q, k, v, r, mask)
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out, ref)
    torch.testing.assert_close(attn, ref_attn)


def test_minmax_normalise_values() -> None:
    r = torch.tensor([[0.2, 0.6, 0.4, 9.0], [0.5, 0.5, 0.5, 0.5], [0.1, 0.9, 0.3, 0.3]])
    valid = torch.tensor([[True, True, True, False], [True] * 4, [False, True, False, False]])
    expected = torch.tensor([[0.0, 1.0, 0.5, 0.0], [0.0] * 4, [0.0] * 4])
    torch.testing.assert_close(minmax_normalise(r, valid), expected)


def test_top_m_prefers_real_agents() -> None:
    risk = torch.tensor([[[0.9, 0.1, 0.5, 0.7]]])
    mask = torch.tensor([[False, True, True, True]])
    idx, valid = select_top_m(risk, mask, 2)
    assert idx.tolist() == [[[2, 3]]] and valid.all()
    idx, valid = select_top_m(risk, mask, 8)
    assert idx.shape == (1, 1, 4) and valid.tolist() == [[[False, True, True, True]]]


def test_gradients_reach_every_parameter_and_input() -> None:
    mrsa, _ = _pair(4, beta=2.0)
    q, k, v, r, mask = (x.requires_grad_(True) if x.is_floating_point() else x for x in _inputs(6, valid=1.0))
    out, _ = mrsa(q, k, v, r, mask)
    out.square().sum().backward()
    for name, param in mrsa.named_parameters():
        assert param.grad is not None and param.grad.abs().sum() > 0, name
    for x in (q, k, v, r):
        assert torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0


def test_gathered_path_equals_dense_path() -> None:
    # P * M = 8 < N = 40: forward gathers the kept agents; forcing the dense path must give the same numbers.
    mrsa, _ = _pair(4, beta=2.0)
    q, k, v, r, mask = _inputs(7, p=2, n=40)
    out_g, attn_g = mrsa(q, k, v, r, mask)
    mrsa._use_gather = lambda idx, n: False  # type: ignore[method-assign]
    out_d, attn_d = mrsa(q, k, v, r, mask)
    torch.testing.assert_close(out_g, out_d, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(attn_g, attn_d, atol=1e-6, rtol=1e-5)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 6), st.integers(1, 30), st.integers(1, 4))
def test_attention_outside_top_m_is_exactly_zero(seed: int, top_m: int, n: int, p: int) -> None:
    mrsa, _ = _pair(top_m, beta=2.0)
    q, k, v, _, mask = _inputs(seed, p=p, n=n, valid=0.8)
    r = torch.randperm(p * n, generator=torch.Generator().manual_seed(seed)).float().reshape(1, p, n) / (p * n)
    r = r.expand(2, p, n).contiguous()  # distinct risks: the top-M set is unique
    _, attn = mrsa(q, k, v, r, mask)
    masked = r.masked_fill(~mask[:, None, :], -1.0)
    rank = masked.argsort(-1, descending=True).argsort(-1)  # (B, P, N) 0 = riskiest
    outside = (rank >= top_m) | ~mask[:, None, :]
    assert torch.all(attn[outside] == 0)
    has = mask.any(-1)
    torch.testing.assert_close(attn.sum(-1)[has], torch.ones(int(has.sum()), p))


def test_mass_on_top_risk_rises_with_beta() -> None:
    q, k, v, r, mask = _inputs(8, n=20, valid=1.0)
    masses = []
    for beta in (0.0, 1.0, 2.0, 4.0, 8.0):
        mrsa, _ = _pair(8, beta=beta)
        _, attn = mrsa(q, k, v, r, mask)
        masses.append(attention_mass_on_top_risk(attn, r, mask))
    for lower, higher in itertools.pairwise(masses):
        assert torch.all(higher > lower)
    assert masses[-1].mean() > 0.5


def test_attention_mass_on_top_risk_values() -> None:
    attn = torch.tensor([[[0.1, 0.6, 0.3]], [[0.0, 0.0, 0.0]]])
    risk = torch.tensor([[[0.2, 0.1, 0.9]], [[0.5, 0.5, 0.5]]])
    mask = torch.tensor([[True, True, False], [False, False, False]])
    mass = attention_mass_on_top_risk(attn, risk, mask)
    assert mass[0, 0].item() == pytest.approx(0.1)  # agent 2 is riskier but padded
    assert torch.isnan(mass[1, 0])


def test_bad_inputs_raise() -> None:
    mrsa, _ = _pair(4)
    q, k, v, r, mask = _inputs(9)
    with pytest.raises(ValueError, match="risk"):
        mrsa(q, k, v, r[:, :, :3], mask)
    with pytest.raises(ValueError, match="key_mask"):
        mrsa(q, k, v, r, mask.float())
    with pytest.raises(ValueError, match="divide"):
        MinimaxRiskSparseAttention(MRSAConfig(), 30, 4, 512)
    with pytest.raises(ValueError, match="top_m"):
        MRSAConfig(top_m=0)


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 10_000), st.sampled_from([2, 8]))
def test_agent_permutation_permutes_attention_and_keeps_output(seed: int, top_m: int) -> None:
    mrsa, _ = _pair(top_m, beta=2.0)
    q, k, v, _, mask = _inputs(seed, p=3, n=12)
    gen = torch.Generator().manual_seed(seed)
    r = torch.randperm(2 * 3 * 12, generator=gen).float().reshape(2, 3, 12) / 72  # distinct: a unique top-M
    perm = torch.randperm(12, generator=gen)
    out, attn = mrsa(q, k, v, r, mask)
    out_p, attn_p = mrsa(q, k[:, perm], v[:, perm], r[..., perm], mask[:, perm])
    torch.testing.assert_close(out_p, out, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(attn_p, attn[..., perm], atol=1e-6, rtol=1e-5)


# The kept risks of one sample: mode 0 meets a threat (0.9), mode 1 is far from everything (risks 0.02, 0.01, 0.0).
KEPT = torch.tensor([[[0.9, 0.1, 0.0], [0.02, 0.01, 0.0]]])
ALL_KEPT = torch.ones(1, 2, 3, dtype=torch.bool)


@pytest.mark.parametrize(
    ("reading", "expected"),
    [
        ("per_mode", [[1.0, 0.1 / 0.9, 0.0], [1.0, 0.5, 0.0]]),  # the threat-free mode's top agent still gets 1
        ("per_sample", [[1.0, 0.1 / 0.9, 0.0], [0.02 / 0.9, 0.01 / 0.9, 0.0]]),
        ("absolute", [[0.9, 0.1, 0.0], [0.02, 0.01, 0.0]]),
    ],
)
def test_normalisation_readings_known_values(reading: str, expected: list[list[float]]) -> None:
    got = normalise_risk(KEPT, ALL_KEPT, reading)
    torch.testing.assert_close(got, torch.tensor([expected]))


def test_normalisation_readings_in_a_threat_free_scene() -> None:
    """Nothing is closing (every risk <= 0.02): per_mode gives every mode's top agent the whole +beta; per_sample
    gives it to one entry of the matrix only; absolute gives almost nothing."""
    calm = torch.tensor([[[0.02, 0.01, 0.0], [0.01, 0.005, 0.0]]])
    per_mode = normalise_risk(calm, ALL_KEPT, "per_mode")
    assert per_mode[0, :, 0].tolist() == [1.0, 1.0]
    per_sample = normalise_risk(calm, ALL_KEPT, "per_sample")
    torch.testing.assert_close(per_sample[0, 1], torch.tensor([0.5, 0.25, 0.0]))
    assert normalise_risk(calm, ALL_KEPT, "absolute").max() <= 0.02


def test_normalisation_ignores_invalid_entries_and_the_reading_reaches_the_bias() -> None:
    valid = torch.tensor([[[True, True, False], [True, True, False]]])
    risk = torch.tensor([[[0.5, 0.3, 9.0], [0.2, 0.1, 9.0]]])
    torch.testing.assert_close(normalise_risk(risk, valid, "per_sample")[0, :, 2], torch.zeros(2))
    torch.testing.assert_close(normalise_risk(risk, valid, "per_sample")[0, 0, 0], torch.tensor(1.0))
    with pytest.raises(ValueError, match="normalise"):
        MRSAConfig(normalise="global")  # type: ignore[arg-type]
    torch.manual_seed(0)
    query, key = torch.randn(1, 2, 8), torch.randn(1, 3, 8)
    mask = torch.ones(1, 3, dtype=torch.bool)
    attn = {}
    for reading in ("per_mode", "per_sample", "absolute"):
        torch.manual_seed(1)
        module = MinimaxRiskSparseAttention(MRSAConfig(top_m=3, beta=2.0, normalise=reading), 8, 2, 16)
        attn[reading] = module(query, key, key, KEPT, mask)[1]
    assert not torch.allclose(attn["per_mode"][0, 1], attn["per_sample"][0, 1])  # the threat-free mode differs
    torch.testing.assert_close(attn["per_mode"][0, 0], attn["per_sample"][0, 0])  # the threat mode does not
