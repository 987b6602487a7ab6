"""Paired closed-loop statistics (gamead.metrics.paired): the exact McNemar test against scipy, the two-level
bootstrap's known values and invariances, and paired differences of hand-made episodes."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import binomtest

from gamead.metrics import paired
from gamead.metrics.paired import mcnemar_exact, paired_bootstrap

# --- McNemar and the bootstrap --------------------------------------------------------------------------------------


@pytest.mark.parametrize("b, c", [(0, 0), (5, 0), (1, 1), (10, 2), (3, 9), (40, 25)])
def test_mcnemar_exact_matches_the_binomial_test(b: int, c: int) -> None:
    expected = 1.0 if b + c == 0 else binomtest(min(b, c), b + c, 0.5).pvalue
    assert mcnemar_exact(b, c) == pytest.approx(expected, rel=1e-9)


def test_mcnemar_known_values() -> None:
    assert mcnemar_exact(5, 0) == pytest.approx(2 / 32)
    assert mcnemar_exact(10, 2) == pytest.approx(2 * (1 + 12 + 66) / 4096)
    assert mcnemar_exact(7, 7) == 1.0


def test_paired_bootstrap_of_a_constant_difference_is_that_constant() -> None:
    mean, low, high = paired_bootstrap({0: np.full(30, -5.0), 1: np.full(10, -5.0)})
    assert mean == low == high == -5.0


def test_paired_bootstrap_empty_is_nan() -> None:
    assert all(math.isnan(v) for v in paired_bootstrap({0: np.array([])}))
    assert all(math.isnan(v) for v in paired_bootstrap({}))


@settings(max_examples=25, deadline=None)
@given(
    st.lists(st.lists(st.sampled_from([-1.0, 0.0, 1.0]), min_size=1, max_size=20), min_size=1, max_size=3),
    st.floats(-50, 50),
)
def test_paired_bootstrap_shifts_with_the_differences(groups: list[list[float]], shift: float) -> None:
    diffs = {i: np.asarray(g) for i, g in enumerate(groups)}
    mean, low, high = paired_bootstrap(diffs, resamples=200)
    m2, l2, h2 = paired_bootstrap({i: g + shift for i, g in diffs.items()}, resamples=200)
    assert (m2, l2, h2) == pytest.approx((mean + shift, low + shift, high + shift), abs=1e-9)
    assert low <= high


def test_seed_spread_widens_the_interval() -> None:
    """Two training seeds that disagree: the CI over seeds and episodes is wider than the episodes of either."""
    rng = np.random.default_rng(0)
    a, b = rng.normal(-10, 1, 200), rng.normal(10, 1, 200)
    _, low, high = paired_bootstrap({0: a, 1: b})
    _, la, ha = paired_bootstrap({0: a})
    assert high - low > 5 * (ha - la) and low < 0 < high


# --- paired differences of episodes ---


def _episodes(collisions: list[int], rc: list[float], first_seed: int = 0, failed: tuple[int, ...] = ()) -> dict:
    """{episode seed: record} with these collision outcomes and route completions; `failed` seeds have status error."""
    return {first_seed + i: ({"status": "error"} if first_seed + i in failed else
                             {"status": "ok", "collision": c, "route_completion": r, "driving_score": r * (1 - c)})
            for i, (c, r) in enumerate(zip(collisions, rc))}  # fmt: skip


def test_paired_difference_known_values() -> None:
    """B − A over the shared seeds: the mean differences, McNemar's discordant counts and p, a failed episode counted
    as paired_score says (0 RC, no collision), a seed only one side has left out."""
    a = _episodes([1, 0, 0, 1, 0], [40.0, 100.0, 100.0, 50.0, 100.0])
    b = _episodes([0, 0, 1, 0, 0, 1], [100.0, 100.0, 60.0, 100.0, 70.0, 10.0], failed=(4,))  # seed 5: only B
    out = paired.paired_difference({7: (a, b)})
    assert out["pairs"] == 5
    assert out["scores"]["collision"]["mean"] == pytest.approx(100.0 * (-1 + 0 + 1 - 1 + 0) / 5)
    assert out["scores"]["route_completion"]["mean"] == pytest.approx((60.0 + 0 - 40.0 + 50.0 - 100.0) / 5)
    assert out["mcnemar"] == {"only_b": 1, "only_a": 2, "p": pytest.approx(paired.mcnemar_exact(1, 2))}
    for score in out["scores"].values():
        assert score["ci_low"] <= score["mean"] <= score["ci_high"]


def test_paired_difference_pools_training_seeds_and_handles_no_pairs() -> None:
    a0, b0 = _episodes([1, 1], [0.0, 0.0]), _episodes([0, 0], [100.0, 100.0])
    a1, b1 = _episodes([0, 0], [100.0, 100.0], 10), _episodes([0, 0], [100.0, 100.0], 10)
    out = paired.paired_difference({0: (a0, b0), 1: (a1, b1)})
    assert out["pairs"] == 4 and out["mcnemar"]["only_a"] == 2 and out["mcnemar"]["only_b"] == 0
    assert out["scores"]["collision"]["mean"] == pytest.approx(-50.0)  # the mean of the seeds' means (-100, 0)
    assert out["scores"]["collision"]["ci_low"] == pytest.approx(-100.0)  # resampling the two seeds
    empty = paired.paired_difference({0: (a0, _episodes([0], [1.0], 99))})
    assert empty["pairs"] == 0 and empty["mcnemar"]["p"] == 1.0
    assert all(math.isnan(s["mean"]) for s in empty["scores"].values())


def test_paired_difference_side_means_and_swapping_the_sides() -> None:
    """Each side's mean is over the paired episodes only; swapping A and B negates the difference and swaps only_a
    and only_b (the same p)."""
    a = _episodes([1, 0, 0, 1], [40.0, 100.0, 100.0, 50.0])
    b = _episodes([0, 0, 1, 0, 1], [100.0, 100.0, 60.0, 100.0, 5.0])  # seed 4 has no partner
    ab, ba = paired.paired_difference({0: (a, b)}), paired.paired_difference({0: (b, a)})
    col = ab["scores"]["collision"]
    assert (col["label"], col["a"], col["b"], col["pairs"]) == ("col %", 50.0, 25.0, 4)
    assert ab["scores"]["route_completion"]["b"] == pytest.approx(90.0)  # seed 4's 5 % is not paired
    assert ba["scores"]["collision"]["mean"] == pytest.approx(-col["mean"])
    assert ba["mcnemar"] == {"only_a": ab["mcnemar"]["only_b"], "only_b": ab["mcnemar"]["only_a"],
                             "p": ab["mcnemar"]["p"]}  # fmt: skip


def test_paired_difference_leaves_out_pairs_without_a_score() -> None:
    """A failed episode has no PRE: its pair is left out of PRE's difference but kept (as 0 RC, no collision) in the
    headline scores."""
    a = {s: {"status": "ok", "collision": 0.0, "route_completion": 100.0, "pre": 2.0} for s in range(3)}
    b = {0: {"status": "error"}, 1: {"status": "ok", "collision": 1.0, "route_completion": 50.0, "pre": 5.0},
         2: {"status": "ok", "collision": 0.0, "route_completion": 100.0, "pre": 3.0}}  # fmt: skip
    out = paired.paired_difference({0: (a, b)}, ("route_completion", "pre"))
    assert out["pairs"] == 3 and list(out["scores"]) == ["route_completion", "pre"]
    assert out["scores"]["pre"]["pairs"] == 2 and out["scores"]["pre"]["mean"] == pytest.approx(2.0)
    assert out["scores"]["route_completion"]["pairs"] == 3
    assert out["scores"]["route_completion"]["mean"] == pytest.approx((-100.0 - 50.0 + 0.0) / 3)
    assert out["mcnemar"] == {"only_a": 0, "only_b": 1, "p": 1.0}


def test_mean_scores_scales_rates_and_skips_missing_values() -> None:
    records = [{"status": "ok", "collision": 1.0, "pre": None}, {"status": "ok", "collision": 0.0, "pre": 4.0},
               {"status": "error"}]  # fmt: skip
    means = paired.mean_scores(records, ("collision", "pre", "efficiency"))
    assert means["collision"] == pytest.approx(100.0 / 3) and means["pre"] == 4.0 and math.isnan(means["efficiency"])
