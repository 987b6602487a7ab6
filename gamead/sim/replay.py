"""`gamead replay`: drive two (or more) planners through the same seeded closed-loop episode, side by side as a GIF.

Each planner drives its own episode of the seed exactly as `gamead closed-loop` does (closed_loop.make_world,
planner_factory, run_episode: the same world, ego and scoring), through a `RecordingPlanner` that keeps, per
keyframe, the observation, the chosen plan and, for a checkpoint, the command's plan modes, the last planner layer's
plan-to-agent attention and MRSA risk of the chosen mode (read from the model's outputs by `OutputTap`, a
transparent wrapper around the checkpoint planner's model). gamead.viz.replay draws the recordings: one column per
planner, a finished episode frozen on its last keyframe while the others go on.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from gamead.sim import controller as ctl
from gamead.sim.closed_loop import ClosedLoopConfig, make_world, run_episode
from gamead.sim.planners import (
    BUILTIN_PLANNERS,
    CheckpointPlanner,
    Planner,
    PlannerFactory,
    planner_factory,
    planner_tag,
)
from gamead.types import EgoStatusIndex, Frame
from gamead.viz.replay import PanelFrame, write_replay
from gamead.world.families import FAMILIES


class OutputTap:
    """Wraps a model: calls it unchanged and keeps its last `Outputs` (`last`); every other attribute is the model's."""

    def __init__(self, model: Any) -> None:
        self.model = model
        self.last: Any = None

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        outputs, memory = self.model(*args, **kwargs)
        self.last = outputs
        return outputs, memory

    def __getattr__(self, name: str) -> Any:
        return getattr(self.model, name)


class RecordingPlanner:
    """A planner that drives like `inner` and records one PanelFrame per plan (`panels`, reset per episode)."""

    def __init__(self, inner: Planner) -> None:
        self.inner = inner
        self.panels: list[PanelFrame] = []
        self.tap: OutputTap | None = None
        self.mrsa = False
        if isinstance(inner, CheckpointPlanner):
            self.tap = OutputTap(inner.model)
            inner.model = self.tap  # type: ignore[assignment]  # the tap calls the model and answers for it
            self.mrsa = getattr(self.tap.model.planner, "risk", None) is not None

    def reset(self, seed: int) -> None:
        self.panels = []
        self.inner.reset(seed)

    def plan(self, frame: Frame) -> np.ndarray:
        plan = np.asarray(self.inner.plan(frame), dtype=np.float64)
        panel = PanelFrame(frame=frame, keyframe=len(self.panels), speed=ego_speed(frame), plan=plan)
        if self.tap is None:
            panel.note = "builtin planner: no attention, no risk"
        else:
            self._model_view(panel, self.tap)
        self.panels.append(panel)
        return plan

    def _model_view(self, panel: PanelFrame, tap: OutputTap) -> None:
        """The chosen mode's row of the last layer's attention and risk, and the command's modes, into `panel`."""
        outputs = tap.last
        out, tokens = outputs.planner, outputs.tokens
        chosen = int(out.chosen_index[0])
        mask = tokens.agent_mask[0].cpu().numpy().astype(bool)  # (N',)
        panel.modes = out.command_plans[0].detach().cpu().numpy().astype(np.float64)  # (M, T, 2)
        panel.mode_scores = out.command_scores[0].detach().cpu().numpy().astype(np.float64)  # (M,)
        attention = out.attention[0, chosen].detach().cpu().numpy()[mask]  # (N'valid,)
        panel.attention = attention
        panel.attention_xy = tokens.agent_pos[0].detach().cpu().numpy()[mask]  # (N'valid, 2)
        panel.on_boxes = not tap.model.needs_images and len(attention) == panel.frame.num_agents
        if self.mrsa:
            panel.risk = out.risk[0, chosen].detach().cpu().numpy()[mask]
        else:
            panel.note = "no MRSA: no risk matrix"


def ego_speed(frame: Frame) -> float:
    """The ego's speed (m/s) from the frame's ego status."""
    return float(np.linalg.norm(frame.ego_status[[EgoStatusIndex.VEL_X, EgoStatusIndex.VEL_Y]]))


def ending(record: Mapping[str, Any]) -> str:
    """How a scored episode (run_episode's record) ended, for the panel title."""
    if record.get("collided_with"):
        return f"collision: {record['collided_with']}"
    if record.get("route_completion", 0.0) >= 100.0:
        return "route completed"
    return "time-out" if record.get("timeout") else "stopped"


def record_episode(
    cfg: ClosedLoopConfig, factory: PlannerFactory | None = None
) -> tuple[list[PanelFrame], dict[str, Any]]:
    """Drive the episode of cfg.seed with cfg.planner (or `factory`) and record it.

    Returns (panels, record): one PanelFrame per keyframe, the last one the world after the final step (no plan;
    `ended` says how the episode ended), and run_episode's scored record.
    """
    world = make_world(cfg)
    planner = RecordingPlanner(
        (factory or planner_factory(cfg.planner, cfg.rescore, cfg.risk_select, cfg.rescore_confidence))(world)
    )
    record = run_episode(world, planner, cfg.seed, cfg)
    last = world.observation()
    panels = planner.panels
    note = "episode over: no plan at the last keyframe"
    panels.append(PanelFrame(frame=last, keyframe=len(panels), speed=ego_speed(last), note=note,
                             ended=ending(record)))  # fmt: skip
    return panels, record


def check_replay(
    planners: Sequence[str],
    family: str,
    seed: int,
    out: str | os.PathLike,
    ego: str,
    names: Sequence[str] | None,
    world_overrides: Mapping[str, Any],
    fps: int,
) -> None:
    """Refuse bad input before any driving, naming the flag (ValueError, FileNotFoundError)."""
    if not planners:
        raise ValueError(f"--planner: expected at least one planner ({', '.join(BUILTIN_PLANNERS)} or a checkpoint)")
    for spec in planners:
        if spec not in BUILTIN_PLANNERS and not Path(spec).is_file():
            raise FileNotFoundError(f"--planner {spec}: expected one of {BUILTIN_PLANNERS} or a checkpoint file")
    if names is not None and len(names) != len(planners):
        raise ValueError(f"--name: expected one per --planner ({len(planners)}), got {len(names)}: {list(names)}")
    if ego not in ctl.EGO_MODELS:
        raise ValueError(f"--ego: expected one of {ctl.EGO_MODELS}, got {ego!r}")
    if family not in FAMILIES:
        raise ValueError(f"--family: expected one of {FAMILIES}, got {family!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"--seed: expected an integer >= 0, got {seed!r}")
    keyframes = world_overrides.get("episode_keyframes")
    if keyframes is not None and (not isinstance(keyframes, int) or keyframes < 1):
        raise ValueError(f"--episode-keyframes: expected an integer >= 1, got {keyframes!r}")
    if fps < 1:
        raise ValueError(f"--fps: expected an integer >= 1, got {fps}")
    path = Path(out)
    if path.suffix.lower() != ".gif":
        raise ValueError(f"--out {out}: expected a .gif file path")
    if path.is_dir():
        raise ValueError(f"--out {out}: expected a file path, found a directory")


def replay(
    planners: Sequence[str],
    family: str,
    seed: int,
    out: str | os.PathLike,
    ego: str = "pid",
    names: Sequence[str] | None = None,
    world_overrides: Mapping[str, Any] | None = None,
    fps: int = 4,
    report: Callable[[str], None] | None = None,
) -> Path:
    """Drive each planner through its own closed-loop episode of `seed` and write the side-by-side GIF to `out`.

    Args:
        planners: checkpoint paths or builtin names (expert, cv, idm), one column each, left to right.
        family: world scenario family (world.FAMILIES).
        seed: the episode seed every planner drives.
        out: the .gif to write (atomically).
        ego: "pid" (Bench2Drive PID + bicycle) or "exact".
        names: column titles (default: planners.planner_tag of each planner).
        world_overrides: WorldConfig fields to replace (e.g. {"episode_keyframes": 20}).
        fps: GIF frames (keyframes) per second; 2 is real time.
        report: called with one line per planner on how its episode went (e.g. print).

    Returns:
        The GIF's path: replay_length frames (the longest episode's keyframes + 1), n x PANEL_SIZE[0] pixels wide.
    """
    overrides = dict(world_overrides or {})
    check_replay(planners, family, seed, out, ego, names, overrides, fps)
    names = list(names) if names is not None else [planner_tag(spec) for spec in planners]
    columns = []
    for spec, name in zip(planners, names):
        cfg = ClosedLoopConfig(planner=spec, family=family, out=str(Path(out).parent), episodes=1, seed=seed,
                               ego=ego, world_overrides=overrides)  # fmt: skip
        panels, record = record_episode(cfg)
        columns.append(panels)
        if report is not None:
            report(f"{name}: {len(panels) - 1} keyframes, {panels[-1].ended}, DS {record['driving_score']:.1f}")
    return write_replay(columns, names, out, fps)
