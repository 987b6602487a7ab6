"""The agent proven without CARLA: the bridge renders our world at the rig's calibration, packs input_data as the
leaderboard does, calls run_step at 20 Hz and drives the VehicleControl through the bicycle; `gamead closed-loop
--through bench2drive` scores whole episodes like the native closed loop."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from gamead import cli
from gamead.bench2drive import bridge as br
from gamead.bench2drive.agent import GameADAgent, get_entry_point, read_config
from gamead.sim import closed_loop as cl
from gamead.types import CAMERA_NAMES
from tests.sim.test_closed_loop_camera import FAMILY, _checkpoint

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")


def test_two_episodes_through_the_bridge_with_a_camera_checkpoint(tmp_path, capsys) -> None:
    torch.set_num_threads(1)
    path = _checkpoint(tmp_path)
    out = tmp_path / "b2d"
    args = ["closed-loop", "--planner", path, "--family", FAMILY, "--episodes", "2", "--episode-keyframes", "3",
            "--out", str(out), "--through", "bench2drive"]  # fmt: skip
    assert cli.main(args) == 0
    stem = f"stage2_{FAMILY}_bench2drive"
    episodes = [json.loads(line) for line in (out / f"episodes_{stem}.jsonl").read_text().splitlines()]
    assert [e["status"] for e in episodes] == ["ok", "ok"], episodes
    assert all(e["through"] == "bench2drive" for e in episodes)
    summary = json.loads((out / f"closed_loop_{stem}.json").read_text())
    assert summary["episodes"] == 2 and summary["through"] == "bench2drive"
    identity = json.loads((out / f"episodes_{stem}.run.json").read_text())["identity"]
    assert identity["through"] == "bench2drive" and identity["through_config"]["gnss_noise_deg"] == 5e-6
    native = cl.ClosedLoopConfig(planner=path, family=FAMILY, out=str(out))
    assert cl.run_key(cl.run_identity(native)) != identity and "through" not in cl.run_identity(native)
    assert "stage2" in capsys.readouterr().out


def test_the_agent_sees_what_the_leaderboard_sends(tmp_path) -> None:
    torch.set_num_threads(1)
    path = _checkpoint(tmp_path)
    cfg = cl.ClosedLoopConfig(planner=path, family=FAMILY, out=str(tmp_path), world_overrides={"episode_keyframes": 1})
    world = br.bridge_world(cfg, br.BridgeConfig(agent_config=path + "+route0_save"))  # the leaderboard's suffix
    bridge = world.ego_follower
    seen, controls = [], []
    real_step = GameADAgent.run_step

    def spy(agent, input_data, timestamp):
        seen.append((input_data, timestamp))
        controls.append(real_step(agent, input_data, timestamp))
        return controls[-1]

    GameADAgent.run_step = spy
    try:
        frame = world.reset(0)
        bridge.reset(0)
        world.step(bridge.plan(frame))
    finally:
        GameADAgent.run_step = real_step
    assert len(seen) == 10  # one keyframe = 10 ticks at 20 Hz
    data, stamp = seen[0]
    assert stamp == 0.0 and seen[1][1] == pytest.approx(0.05)
    for name in CAMERA_NAMES:
        frame_id, image = data[name]
        assert frame_id == 0 and image.dtype == np.uint8 and image.shape == (36, 64, 4)  # 16:9 at the model width
        assert (image[..., 3] == 255).all()
    assert data["GPS"][1].shape == (3,) and data["IMU"][1].shape == (7,)
    assert np.isnan(data["IMU"][1][6]) and np.isfinite(seen[5][0]["IMU"][1][6])  # the compass guard was exercised
    assert set(data["SPEED"][1]) == {"speed"}
    assert all(np.isfinite([c.throttle, c.steer, c.brake]).all() for c in controls)
    assert all(0.0 <= c.throttle <= 0.75 and -1.0 <= c.steer <= 1.0 for c in controls)
    agent = bridge.agent
    assert agent.planner.memory is not None  # the model ran (once: tick 0 of the keyframe)
    assert len(world.sim_states) == 1 + world.config.substeps


def test_entry_point_config_and_refusals(tmp_path) -> None:
    assert get_entry_point() == "GameADAgent"
    path = _checkpoint(tmp_path)
    conf = tmp_path / "agent.json"
    conf.write_text(json.dumps({"checkpoint": "stage2/checkpoint.pt", "stuck_seconds": 0}))
    cfg = read_config(str(conf) + "+save")
    assert cfg.checkpoint == path and cfg.stuck_seconds == 0
    with pytest.raises(FileNotFoundError, match="TEAM_CONFIG"):
        read_config(str(tmp_path / "missing.pt"))
    with pytest.raises(ValueError, match="must be a checkpoint"):
        br.closed_loop_hooks("idm")
    with pytest.raises(ValueError, match="call set_global_plan and setup first"):
        GameADAgent().run_step({}, 0.0)


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ('{"checkpoint": "c.pt", "model_every": "10"}', r"'model_every' must be a JSON int, got \"10\""),
        ('{"checkpoint": "c.pt", "model_every": [10]}', r"'model_every' must be a JSON int, got \[10\]"),
        ('{"checkpoint": null}', r"'checkpoint' must be a JSON str, got null"),
        ('{"checkpoint": "c.pt", "rescore": 1}', r"'rescore' must be a JSON bool, got 1"),
        ('{"checkpoint": "c.pt", "stuck_seconds": true}', r"'stuck_seconds' must be a JSON float, got true"),
        ('{"checkpoint": "c.pt", "model_every": 0}', r"agent\.json: AgentConfig: model_every"),
        ("[1, 2]", r"expected a JSON object .* got a list"),
        ("7", r"expected a JSON object .* got a int"),
        ("{not json", r"agent\.json: not valid JSON"),
    ],
)
def test_the_agent_config_names_the_file_the_key_and_the_type(tmp_path, text: str, fragment: str) -> None:
    conf = tmp_path / "agent.json"
    conf.write_text(text)
    with pytest.raises(ValueError, match=fragment):
        read_config(str(conf))


def test_run_step_names_the_sensor_and_takes_the_speedometers_none(tmp_path) -> None:
    from gamead.bench2drive import agent as agent_lib
    from gamead.bench2drive import rig

    assert agent_lib._speed({"speed": None}) == 0.0 and agent_lib._speed({"speed": 3}) == 3.0
    with pytest.raises(ValueError, match=r"input_data\['SPEED'\]: expected a finite speed, got nan"):
        agent_lib._speed({"speed": float("nan")})
    image = np.zeros((36, 64, 4), dtype=np.float32)
    with pytest.raises(ValueError, match=r"uint8 BGRA image, got float32 \(36, 64, 4\)"):
        rig.fit_images({name: image for name in CAMERA_NAMES}, 64, 36)
