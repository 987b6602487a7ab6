"""`gamead replay`: planners drive the same seeded closed-loop episode, drawn side by side as a GIF, one column each;
a finished episode freezes on its last keyframe; learned planners show attention and MRSA risk; bad input exits 2."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from gamead import cli
from gamead.config import tiny_object
from gamead.io import save_torch
from gamead.model import build_model
from gamead.sim.closed_loop import ClosedLoopConfig
from gamead.sim.replay import record_episode, replay
from gamead.viz.replay import PANEL_SIZE, write_replay

FAMILY = "merge"
SEED = 3


def _frames(path) -> list[np.ndarray]:
    """Every frame of a GIF as (H, W, 3) uint8."""
    image = Image.open(path)
    out = []
    for i in range(image.n_frames):
        image.seek(i)
        out.append(np.asarray(image.convert("RGB")))
    return out


def _checkpoint(path, baseline: bool = False) -> str:
    torch.manual_seed(0)
    cfg = tiny_object()
    if baseline:
        cfg = cfg.replace(modules=cfg.modules.baseline())
    path.parent.mkdir(parents=True, exist_ok=True)
    save_torch({"model": build_model(cfg).state_dict(), "config": cfg.to_dict(), "step": 1}, path)
    return str(path)


def _episode(planner: str, keyframes: int):
    cfg = ClosedLoopConfig(planner=planner, family=FAMILY, out="unused", episodes=1, seed=SEED, ego="exact",
                           world_overrides={"episode_keyframes": keyframes})  # fmt: skip
    return record_episode(cfg)


def test_a_replay_of_two_planners_has_one_column_each_and_the_longest_episodes_frames(tmp_path):
    lines = []
    path = replay(["expert", "cv"], FAMILY, SEED, tmp_path / "r.gif", ego="exact",
                  world_overrides={"episode_keyframes": 3}, report=lines.append)  # fmt: skip
    frames = _frames(path)
    assert len(frames) == 3 + 1  # keyframes 0 ... 3: the first observation, then one per step
    assert frames[0].shape == (PANEL_SIZE[1], 2 * PANEL_SIZE[0], 3)
    assert [line.split(":")[0] for line in lines] == ["expert", "cv"]
    width = PANEL_SIZE[0]
    assert not np.array_equal(frames[0][:, :width], frames[1][:, :width])  # the expert's panel moves on


def test_a_finished_episode_freezes_on_its_last_keyframe_while_the_other_goes_on(tmp_path):
    short, record = _episode("cv", 2)
    long, _ = _episode("expert", 4)
    assert [p.keyframe for p in short] == [0, 1, 2] and len(long) == 5
    assert short[-1].plan is None and short[-1].ended == "time-out" and record["keyframes"] == 3
    assert "episode over" in short[-1].note
    assert all(p.ended == "" and p.plan is not None for p in short[:-1])
    frames = _frames(write_replay([short, long], ["cv", "expert"], tmp_path / "r.gif", fps=2))
    assert len(frames) == 5
    width = PANEL_SIZE[0]
    left, right = [f[:, :width] for f in frames], [f[:, width:] for f in frames]
    assert all(np.array_equal(left[2], left[k]) for k in (3, 4))  # frozen, pixel for pixel
    assert not np.array_equal(left[1], left[2])
    assert not np.array_equal(right[2], right[3]) and not np.array_equal(right[3], right[4])


def test_learned_planners_record_the_chosen_modes_attention_and_mrsa_risk(tmp_path):
    game = _checkpoint(tmp_path / "GameAD" / "checkpoint.pt")
    base = _checkpoint(tmp_path / "SparseDrive" / "checkpoint.pt", baseline=True)
    for planner, mrsa in ((game, True), (base, False)):
        panels, _ = _episode(planner, 2)
        first = panels[0]
        assert first.modes is not None and first.modes.ndim == 3 and first.modes.shape[1:] == first.plan.shape
        assert first.attention is not None and first.on_boxes
        assert first.attention.shape == (first.frame.num_agents,) and np.isfinite(first.attention).all()
        assert (first.risk is not None) == mrsa
        assert ("no MRSA" in first.note) == (not mrsa)
    path = replay([game, "cv"], FAMILY, SEED, tmp_path / "out" / "r.gif", names=["GameAD", "CV"],
                  world_overrides={"episode_keyframes": 2})  # fmt: skip
    assert len(_frames(path)) == 3


def test_the_cli_writes_a_replay(tmp_path, capsys):
    out = tmp_path / "r.gif"
    argv = ["replay", "--planner", "cv", "--planner", "idm", "--name", "CV", "--name", "IDM", "--family", FAMILY,
            "--seed", str(SEED), "--episode-keyframes", "2", "--out", str(out)]  # fmt: skip
    assert cli.main(argv) == 0
    assert f"wrote {out}" in capsys.readouterr().out
    assert Image.open(out).size == (2 * PANEL_SIZE[0], PANEL_SIZE[1])


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--planner", "cv", "--family", "moon"], "--family: expected one of"),
        (["--planner", "missing.pt", "--family", FAMILY], "--planner missing.pt"),
        (["--planner", "cv", "--planner", "idm", "--name", "only-one", "--family", FAMILY], "--name: expected one"),
        (["--planner", "cv", "--family", FAMILY, "--episode-keyframes", "0"], "--episode-keyframes"),
    ],
)
def test_the_cli_refuses_bad_input_with_exit_2(tmp_path, capsys, extra, message):
    out = tmp_path / "r.gif"
    assert cli.main(["replay", *extra, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("gamead replay: error: ") and message in err and "Traceback" not in err
    assert not out.exists()


def test_the_cli_refuses_an_output_that_is_not_a_gif(tmp_path, capsys):
    assert cli.main(["replay", "--planner", "cv", "--family", FAMILY, "--out", str(tmp_path / "r.mp4")]) == 2
    assert "--out" in capsys.readouterr().err
