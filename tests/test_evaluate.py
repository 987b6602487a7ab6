"""Open-loop evaluation with the planner's collision-aware rescoring on and off (issue 12, point 7)."""

from __future__ import annotations

import json

import numpy as np

from gamead.checkpoint import CHECKPOINT
from gamead.cli import main
from gamead.config import get_config
from gamead.evaluate import METRICS_JSON, RESULTS_NPZ, evaluate
from gamead.testing.fakes import random_store
from gamead.train import train


def test_eval_with_and_without_rescoring(tmp_path) -> None:
    data = random_store(tmp_path / "data", 3, num_frames=6, max_agents=12)
    cfg = get_config("tiny-object").replace(train__steps=2, train__batch_size=2, train__checkpoint_every=2)
    train(cfg, data, tmp_path / "run", progress=False)
    ckpt = tmp_path / "run" / CHECKPOINT
    on = evaluate(ckpt, data, tmp_path / "on", batch_size=2, progress=False)
    off = evaluate(ckpt, data, tmp_path / "off", batch_size=2, progress=False, rescore=False)
    assert on["rescore"] is True and off["rescore"] is False
    assert np.isfinite(on["L2_avg"]) and np.isfinite(off["L2_avg"])
    plans_on, plans_off = (
        np.load(tmp_path / "on" / RESULTS_NPZ)["pred"],
        np.load(tmp_path / "off" / RESULTS_NPZ)["pred"],
    )
    assert plans_on.shape == plans_off.shape and not np.allclose(plans_on, plans_off)  # rescoring moved some plans
    assert main(["eval", "--ckpt", str(ckpt), "--data", data, "--out", str(tmp_path / "cli"), "--no-rescore"]) == 0
    assert json.loads((tmp_path / "cli" / METRICS_JSON).read_text())["rescore"] is False
    # the risk-aware mode choice: recorded, and a large weight moves some plans
    risky = evaluate(ckpt, data, tmp_path / "risky", batch_size=2, progress=False, risk_select=50.0)
    assert on["risk_select"] == 0.0 and risky["risk_select"] == 50.0
    assert not np.allclose(np.load(tmp_path / "risky" / RESULTS_NPZ)["pred"], plans_on)
