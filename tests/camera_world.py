"""The tiny rendered world and the `gamead camera-study` command line the camera-study tests share."""

from __future__ import annotations

from pathlib import Path


def tiny_camera_study(tmp_path: Path, keyframes: int) -> list[str]:
    """Record 3 intersection scenes of `keyframes` keyframes with 96 x 32 cameras under tmp_path/world; return the
    argv of a one-seed, RTA off / on camera study on them (1 train, 1 validation, 1 test scene; 2 workers), results
    under tmp_path/res, runs under tmp_path/runs. The caller sets SDL_VIDEODRIVER=offscreen."""
    from gamead.data.record import record_dataset

    data = tmp_path / "world"
    record_dataset("intersection", 3, data, workers=1, seed=0, cameras=True, resolution=(96, 32),
                   world_overrides={"episode_keyframes": keyframes}, progress=False)  # fmt: skip
    return ["camera-study", "--data", str(data), "--out", str(tmp_path / "runs"), "--results", str(tmp_path / "res"),
            "--chunk", "1", "--train-per-family", "1", "--val-per-family", "1", "--variants", "rta_off", "rta",
            "--seeds", "0", "--workers", "2"]  # fmt: skip
