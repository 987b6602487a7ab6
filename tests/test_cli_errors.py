"""The CLI error catalogue (issue 10): every expected failure is one line `gamead VERB: error: ...` naming the file,
flag or field and what was expected, with its exit code (2 bad input, 3 failed closed-loop episodes, 130 Ctrl-C), and
never a traceback.

Each row: an id, a setup `(tmp_path) -> argv` that makes the bad input, the exit code, and a fragment (regex) the
message must contain. A row is a contract: add one for every new expected failure.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch

from gamead import cli
from gamead.config import tiny_object
from gamead.io import save_torch
from gamead.model import build_model

CL = ["closed-loop", "--family", "merge", "--episodes", "1", "--episode-keyframes", "2"]


def _file(tmp: Path, name: str, text: str = "x") -> str:
    path = tmp / name
    path.write_text(text)
    return str(path)


def _checkpoint(tmp: Path, name: str = "run/checkpoint.pt", nan: bool = False) -> str:
    torch.manual_seed(0)
    cfg = tiny_object()
    state = build_model(cfg).state_dict()
    if nan:
        state = {k: torch.full_like(v, float("nan")) if v.is_floating_point() else v for k, v in state.items()}
    path = tmp / name
    path.parent.mkdir(parents=True, exist_ok=True)
    save_torch({"model": state, "config": cfg.to_dict(), "step": 1}, path)
    return str(path)


def _foreign_torch_file(tmp: Path) -> str:
    torch.save({"weights": torch.zeros(2)}, tmp / "other.pt")
    return str(tmp / "other.pt")


def _mismatched_run(tmp: Path) -> list[str]:
    ckpt = _checkpoint(tmp)
    assert cli.main([*CL, "--planner", ckpt, "--out", str(tmp / "cl")]) == 0
    torch.manual_seed(1)  # the same path, retrained
    cfg = tiny_object()
    save_torch({"model": build_model(cfg).state_dict(), "config": cfg.to_dict(), "step": 2}, ckpt)
    return [*CL, "--planner", ckpt, "--out", str(tmp / "cl")]


def _store(tmp: Path) -> str:
    from gamead.testing.fakes import random_store

    return random_store(tmp / "data", 3, num_frames=6, max_agents=4, max_map=3)


def _train_argv(tmp: Path, *extra: str) -> list[str]:
    return ["train", "--data", _store(tmp), "--out", str(tmp / "run"), "--batch-size", "2", *extra]


def _trained(tmp: Path, *extra: str) -> list[str]:
    """A finished 2-step run in tmp/run; returns the train argv plus `extra` for the second call."""
    assert cli.main(_train_argv(tmp, "--steps", "2")) == 0
    return [*_train_argv(tmp), *extra]


def _resumed_elsewhere(tmp: Path) -> list[str]:
    from gamead.testing.fakes import random_store

    argv = _trained(tmp, "--resume", "--steps", "3")
    other = random_store(tmp / "other", 3, num_frames=6, max_agents=4, max_map=3, seed=5)
    return [*argv[:2], other, *argv[3:]]


def _results(tmp: Path, name: str = "r.npz", **replace: np.ndarray) -> str:
    """A valid planning results file (2 samples driving straight, one far box) with arrays replaced."""
    pred = np.repeat(np.stack([np.arange(1.0, 7.0), np.zeros(6)], -1)[None], 2, 0)  # (S, T, 2)
    arrays = {"pred": pred, "gt": pred + [0.0, 0.1], "gt_mask": np.ones((2, 6), bool),
              "boxes": np.tile([50.0, 50.0, 4.0, 2.0, 0.0], (2, 6, 1, 1)), "box_mask": np.ones((2, 6, 1), bool),
              "box_vel": np.zeros((2, 6, 1, 2))}  # fmt: skip
    np.savez(tmp / name, **{**arrays, **replace})
    return str(tmp / name)


def _truncated(tmp: Path) -> str:
    path = Path(_results(tmp))
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    return str(path)


def _plain_npy(tmp: Path) -> str:
    np.save(tmp / "pred.npy", np.zeros((2, 6, 2)))
    return str(tmp / "pred.npy")


def _recorded(tmp: Path, *flags: str) -> list[str]:
    argv = ["record", "--family", "highway", "--scenes", "1", "--out", str(tmp / "d"), "--keyframes", "2"]
    assert cli.main(argv) == 0
    return [*argv, *flags]


def _npz(tmp: Path, name: str = "r.npz", **arrays: np.ndarray) -> str:
    np.savez(tmp / name, **arrays)
    return str(tmp / name)


CASES: list[tuple[str, Callable[[Path], list[str]], int, str]] = [
    # --- closed-loop ---
    ("closed-loop negative seed", lambda t: [*CL, "--planner", "cv", "--out", str(t), "--seed", "-1"], 2,
     r"--seed: expected a seed >= 0"),
    ("closed-loop out is a file", lambda t: [*CL, "--planner", "cv", "--out", _file(t, "f")], 2,
     r"--out .*/f: expected a directory"),
    ("closed-loop unknown planner", lambda t: [*CL, "--planner", str(t / "nope.pt"), "--out", str(t)], 2,
     r"--planner .*nope\.pt: expected one of"),
    ("closed-loop torch file without gamead keys",
     lambda t: [*CL, "--planner", _foreign_torch_file(t), "--out", str(t / "o")], 2, r"other\.pt: not a gamead"),
    ("closed-loop checkpoint retrained in place", _mismatched_run, 2,
     r"episodes_run_merge\*\.jsonl: holds episodes of a different run \(differs in: planner\.sha256\).*--restart"),
    ("closed-loop failed episodes", lambda t: [*CL, "--planner", _checkpoint(t, nan=True), "--out", str(t / "o")], 3,
     r"1 of 1 episodes failed \(seeds 0; first error: ValueError: checkpoint planner: expected a finite .* got non-"),
    ("closed-loop negative risk-select", lambda t: [*CL, "--planner", "cv", "--out", str(t), "--risk-select", "-1"],
     2, "--risk-select: expected a weight >= 0"),
    ("closed-loop bad shard", lambda t: [*CL, "--planner", "cv", "--out", str(t), "--shard", "2/2"], 2,
     r"--shard: expected i/n"),
    # --- study ---
    ("study empty store", lambda t: ["study", "--data", str(t), "--out", str(t / "o")], 2,
     r"--data .*: holds no complete scenes"),
    ("study without the baseline", lambda t: ["study", "--data", str(t), "--variants", "gamead"], 2,
     r"--variants: the study compares against 'baseline'; include it"),
    ("study validation seeds overlap the test seeds",
     lambda t: ["study", "--data", str(t), "--val-seed", "40010"], 2, r"--val-seed 40010: validation episode seeds"),
    # --- nuScenes ---
    ("convert-nuscenes without tables", lambda t: ["convert-nuscenes", "--dataroot", str(t), "--out", str(t / "o")],
     2, r"--dataroot .*: expected a nuScenes root holding v1\.0-trainval/"),
    ("eval-nuscenes-detection without tables",
     lambda t: ["eval-nuscenes-detection", _file(t, "r.json", "{}"), "--dataroot", str(t), "--version", "v1.0-mini",
                "--out", str(t / "o")], 2, r"expected a nuScenes root holding v1\.0-mini/"),
    # --- configs ---
    ("train config file not JSON",
     lambda t: ["train", "--config", _file(t, "c.json", "{oops"), "--data", str(t), "--out", str(t / "r")], 2,
     r"c\.json: expected a config JSON file, not valid JSON"),
    ("train config file not an object",
     lambda t: ["train", "--config", _file(t, "c.json", "[1]"), "--data", str(t), "--out", str(t / "r")], 2,
     r"c\.json: expected a JSON object"),
    ("train config file with an unknown key",
     lambda t: ["train", "--config", _file(t, "c.json", json.dumps({"trian": {}})), "--data", str(t), "--out",
                str(t / "r")], 2, r"c\.json: .*trian"),
    ("train unknown preset", lambda t: ["train", "--config", "nope", "--data", str(t), "--out", str(t / "r")], 2,
     r"unknown preset 'nope'"),
    # --- train ---
    ("train out holds a finished run", lambda t: _trained(t, "--steps", "3"), 2,
     r"run: holds a finished run \(checkpoint\.pt at step 2 of 2\); pass --resume to continue it or --overwrite"),
    ("train resume below the step reached", lambda t: _trained(t, "--resume", "--steps", "1"), 2,
     r"--steps 1: .*checkpoint\.pt is already at step 2"),
    ("train resume with another batch size", lambda t: _trained(t, "--resume", "--batch-size", "3"), 2,
     r"--batch-size 3: .*checkpoint\.pt was trained with train\.batch_size 2"),
    ("train resume with --baseline", lambda t: _trained(t, "--resume", "--steps", "3", "--baseline"), 2,
     r"--resume: .*checkpoint\.pt was trained with another config \(differs in: modules\.mrsa, .*modules\.spa"),
    ("train resume with another --config",
     lambda t: _trained(t, "--resume", "--steps", "3", "--config", "small-object"), 2,
     r"differs in: encoder\.embed_dim, .*name"),
    ("train resume on another store", lambda t: _resumed_elsewhere(t), 2,
     r"--data .*other \(3 scenes\): .*checkpoint\.pt was trained on .*data \(3 scenes\), another store"),
    ("train resume and overwrite", lambda t: _train_argv(t, "--resume", "--overwrite"), 2,
     r"--resume and --overwrite: pick one"),
    ("train zero steps", lambda t: _train_argv(t, "--steps", "0"), 2,
     r"train\.steps \(--steps\): expected an integer >= 1, got 0"),
    ("train negative steps", lambda t: _train_argv(t, "--steps", "-3"), 2, r"expected an integer >= 1, got -3"),
    ("eval torch file without gamead keys",
     lambda t: ["eval", "--ckpt", _foreign_torch_file(t), "--data", str(t), "--out", str(t / "e")], 2,
     r"other\.pt: not a gamead checkpoint \(missing keys \['model', 'config', 'step'\]\)"),
    # --- demo: settings are checked before anything is recorded ---
    ("demo unknown preset", lambda t: ["demo", "--out", str(t / "demo"), "--preset", "nope"], 2,
     r"--preset 'nope': expected one of"),
    ("demo camera preset", lambda t: ["demo", "--out", str(t / "demo"), "--preset", "tiny-camera"], 2,
     r"--preset 'tiny-camera': the demo trains in object mode"),
    ("demo zero steps", lambda t: ["demo", "--out", str(t / "demo"), "--steps", "0"], 2,
     r"demo\.steps \(--steps\): expected an integer >= 1, got 0"),
    # --- eval-planning: results files and parameters ---
    ("eval-planning empty file", lambda t: ["eval-planning", _file(t, "empty.npz", "")], 2,
     r"empty\.npz: not a readable \.npz file"),
    ("eval-planning truncated archive", lambda t: ["eval-planning", _truncated(t)], 2, r"r\.npz: not a readable"),
    ("eval-planning plain .npy", lambda t: ["eval-planning", _plain_npy(t)], 2, r"pred\.npy: .*\(\.npy\)"),
    ("eval-planning object array", lambda t: ["eval-planning", _results(t, scene=np.array([{}, {}], object))], 2,
     r"r\.npz: scene: an object \(pickled\) array"),
    ("eval-planning missing arrays", lambda t: ["eval-planning", _npz(t, pred=np.zeros((2, 6, 2)))], 2,
     r"r\.npz: missing arrays \['gt', 'gt_mask', 'boxes', 'box_mask', 'box_vel'\]"),
    ("eval-planning values that overflow",
     lambda t: ["eval-planning", _results(t, pred=np.full((2, 6, 2), 1e160))], 2, r"r\.npz: pred: value too large"),
    ("eval-planning tau 0", lambda t: ["eval-planning", _results(t), "--tau", "0"], 2,
     r"--tau: expected a finite number > 0, got 0"),
    ("eval-planning sigma nan", lambda t: ["eval-planning", _results(t), "--sigma", "nan"], 2,
     r"--sigma: expected a finite number > 0, got nan"),
    # --- record: a rerun never mixes parameters ---
    ("record rerun with another seed", lambda t: _recorded(t, "--seed", "7"), 2,
     r"recorded with --seed 0; this run asks for --seed 7"),
    ("record rerun with cameras", lambda t: _recorded(t, "--cameras"), 2,
     r"--cameras off; this run asks for --cameras on"),
    # --- output paths ---
    ("eval-planning --json is a directory",
     lambda t: ["eval-planning", _npz(t, pred=np.zeros(1)), "--json", str(t)], 2,
     r"--json .*: expected a file path, found a directory"),
    ("anchors --out is a directory", lambda t: ["anchors", "--data", str(t), "--out", str(t)], 2,
     r"--out .*: expected a file path, found a directory"),
    ("record --out is a file",
     lambda t: ["record", "--family", "merge", "--scenes", "1", "--out", _file(t, "f")], 2,
     r"--out .*/f: expected a directory"),
    # --- record: bad numbers are refused before anything is written (the test below checks nothing is) ---
    ("record --workers 0", lambda t: ["record", "--family", "merge", "--scenes", "1", "--workers", "0",
                                      "--out", str(t / "new")], 2, r"--workers: expected >= 1, got 0"),
    ("record --seed -1", lambda t: ["record", "--family", "merge", "--scenes", "1", "--seed", "-1",
                                    "--out", str(t / "new")], 2, r"--seed: expected >= 0"),
    ("record --keyframes 0", lambda t: ["record", "--family", "merge", "--scenes", "1", "--keyframes", "0",
                                        "--out", str(t / "new")], 2, r"episode_keyframes: expected >= 1, got 0"),
    # --- the bridge refuses a file the native closed loop refuses, before any episode ---
    ("closed-loop through bench2drive junk checkpoint",
     lambda t: [*CL, "--planner", _file(t, "junk.pt", "junk"), "--out", str(t / "new"), "--through", "bench2drive"],
     2, r"junk\.pt: not a readable gamead checkpoint \("),
    # --- outputs whose folder is a file, or that cannot be written: the flag or the file asked for is named ---
    ("replay --out under a file", lambda t: ["replay", "--planner", "cv", "--planner", "idm", "--family", "merge",
                                             "--out", _file(t, "f") + "/x.gif"], 2,
     r"--out .*/f/x\.gif: its folder .*/f is a file"),
    ("study --results is a file", lambda t: ["study", "--data", str(t), "--out", str(t / "o"), "--results",
                                             _file(t, "res")], 2, r"--results .*/res: expected a directory"),
    ("replay --out in an unwritable place", lambda t: ["replay", "--planner", "cv", "--planner", "idm", "--family",
                                                       "merge", "--episode-keyframes", "2", "--out", "/proc/r.gif"],
     2, r"^gamead replay: error: /proc/r\.gif: cannot write it there"),
    # --- camera training on a store without images: one line, nothing left behind (the test checks "new") ---
    ("train camera config on an object store",
     lambda t: ["train", "--config", "tiny-camera", "--data", _store(t), "--out", str(t / "new"), "--steps", "1"], 2,
     r"--data .*: its frames have no camera images, which the camera config 'tiny-camera' reads; record"),
    # --- study settings refused before any training ---
    ("study --episode-keyframes 0", lambda t: ["study", "--data", str(t), "--out", str(t / "o"),
                                               "--episode-keyframes", "0"], 2,
     r"study\.episode_keyframes \(--episode-keyframes\): expected an integer >= 1, got 0"),
    ("study --stop-after -1", lambda t: ["study", "--data", str(t), "--out", str(t / "o"), "--stop-after", "-1"], 2,
     r"--stop-after -1\.0: expected minutes >= 0"),
    ("camera-study --stop-after nan", lambda t: ["camera-study", "--data", str(t), "--out", str(t / "o"),
                                                 "--stop-after", "nan"], 2, r"--stop-after nan: expected minutes"),
    # --- a pickled checkpoint: one line, no advice to load it unsafely ---
    ("closed-loop pickled checkpoint", lambda t: [*CL, "--planner", _pickled(t), "--out", str(t / "o")], 2,
     r"pickled\.pt: not a readable gamead checkpoint \(it holds pickled Python objects; [^\n]*\)$"),
]  # fmt: skip


def _pickled(tmp: Path) -> str:
    import collections

    torch.save({"model": {}, "config": {}, "step": 1, "extra": collections.deque([1])}, tmp / "pickled.pt")
    return str(tmp / "pickled.pt")


@pytest.mark.parametrize(("setup", "code", "fragment"), [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_cli_error_catalogue(tmp_path, capsys, setup, code, fragment) -> None:
    argv = setup(tmp_path)
    capsys.readouterr()
    assert cli.main(argv) == code
    err = capsys.readouterr().err
    last = err.strip().splitlines()[-1]  # progress bars may come before it
    assert last.startswith(f"gamead {argv[0]}: error: "), err
    assert re.search(fragment, last), err
    assert "Traceback" not in err
    if argv[0] == "demo":
        assert not (tmp_path / "demo" / "data").exists()  # refused before recording
    assert not (tmp_path / "new").exists()  # refused before writing anything
    assert "weights_only=False" not in err


def test_ctrl_c_says_what_was_kept_and_exits_130(tmp_path, capsys, monkeypatch) -> None:
    from gamead.sim import closed_loop

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(closed_loop, "run_closed_loop", interrupted)
    assert cli.main([*CL, "--planner", "cv", "--out", str(tmp_path / "o")]) == 130
    err = capsys.readouterr().err
    assert f"interrupted; finished episodes in {tmp_path / 'o'} are kept; rerun the same command" in err


def test_a_real_process_prints_one_line_and_no_traceback(tmp_path) -> None:
    run = subprocess.run(
        [sys.executable, "-m", "gamead.cli", *CL, "--planner", "cv", "--out", str(tmp_path), "--seed", "-3"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 2
    assert run.stderr.strip().splitlines() == [
        "gamead closed-loop: error: --seed: expected a seed >= 0 (episode seeds are seed, seed + 1, ...), got -3"
    ]


@pytest.mark.parametrize(
    ("verb", "argv"),
    [
        ("train", lambda t: ["train", "--data", _store(t), "--out", str(t / "out"), "--steps", "1"]),
        ("record", lambda t: ["record", "--family", "merge", "--scenes", "1", "--keyframes", "2", "--out",
                              str(t / "out")]),
    ],
)  # fmt: skip
def test_a_second_job_on_one_folder_stops_at_once_naming_the_first(tmp_path, capsys, verb: str, argv) -> None:
    import os

    from gamead.workers import exclusive

    args = argv(tmp_path)
    with exclusive(tmp_path / "out" / f".{verb}.lock", "held"):  # the first job, still running
        assert cli.main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert f"another `gamead {verb}` (pid {os.getpid()}) is writing this folder" in err, err
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == [f".{verb}.lock"]  # nothing else written


def test_every_long_job_holds_its_folders_lock(tmp_path) -> None:
    from gamead.data.bench2drive import convert_bench2drive
    from gamead.data.nuscenes import convert_nuscenes
    from gamead.errors import RunLocked
    from gamead.study.camera import CameraStudyConfig, run_camera_study
    from gamead.study.plan import StudyConfig
    from gamead.study.runner import run_study
    from gamead.workers import exclusive

    out = tmp_path / "out"
    jobs = {
        "study": lambda: run_study(StudyConfig(data=str(tmp_path), out=str(out))),
        "camera-study": lambda: run_camera_study(CameraStudyConfig(data=str(tmp_path), out=str(out))),
        "convert-bench2drive": lambda: convert_bench2drive(tmp_path, out),
        "convert-nuscenes": lambda: convert_nuscenes(tmp_path, "v1.0-mini", out),
    }
    for verb, job in jobs.items():
        with exclusive(out / f".{verb}.lock", "held"), pytest.raises(RunLocked, match=f"another `gamead {verb}`"):
            job()


def test_version_and_help_say_what_gamead_is_demo_first(capsys) -> None:
    from gamead import __version__

    with pytest.raises(SystemExit) as info:
        cli.main(["--version"])
    assert info.value.code == 0 and capsys.readouterr().out.strip() == f"gamead {__version__}"
    with pytest.raises(SystemExit):
        cli.main(["--help"])
    text = capsys.readouterr().out
    assert "GameAD end-to-end autonomous driving" in text and "thin argument parsing" not in text
    verbs = [line.split()[0] for line in text.splitlines() if line.startswith("    ") and not line.startswith("     ")]
    assert verbs[0] == "demo" and {"record", "train", "export", "bench2drive-scores"} <= set(verbs)
