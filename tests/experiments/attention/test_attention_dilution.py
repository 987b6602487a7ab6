"""experiments/attention/attention_dilution.py: at initialisation MRSA puts several times plain attention's mass on
the one threatening agent, which plain attention spreads about uniformly."""

from __future__ import annotations

import pytest

from experiments.attention.attention_dilution import dilution_row


def test_synthetic_dilution_runs_and_mrsa_beats_plain() -> None:
    row = dilution_row(agents=24, scenes=16, dim=32, top_m=4, beta=2.0, seed=0)
    assert row["threat_is_top_risk"] > 0.9
    assert row["plain"] == pytest.approx(1 / 24, rel=0.3)  # random init: close to uniform
    assert row["mrsa"] > 3 * row["plain"]
