"""Side-by-side replays: one column per planner, one GIF frame per keyframe, drawn from recorded closed-loop drives.

This module only draws: it takes what a drive recorded per keyframe (`PanelFrame`, plain arrays) and writes an
animated GIF (Pillow); gamead.sim.replay drives the planners and records them. Each panel is the BEV around the ego
(plots.draw_bev: map polylines, the ego box, the plan modes faint and the chosen plan thick) with the agent boxes
coloured by class, their outlines drawn red and thick by the chosen mode's plan-to-agent attention of the last
planner layer, and a strip below with the most attended agents' attention and MRSA risk (chosen mode) or the reason
there is none. The title gives the planner, its keyframe, its speed and, on an episode's last frame, how it ended
(a collision in red, with the class of what it hit). A column whose episode has ended freezes on its last frame
(pixel for pixel) while the others go on.
"""

from __future__ import annotations

import dataclasses
import io
import os
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Polygon as PolygonPatch

from gamead import geometry
from gamead.io import atomic_open
from gamead.types import AGENT_CLASSES, BoxIndex, Frame
from gamead.viz import plots

PANEL_SIZE: tuple[int, int] = (360, 480)
"""Width, height of one planner's panel in pixels; a replay of n planners is n x 360 pixels wide."""
_DPI = 80
CLASS_COLORS: dict[str, str] = {
    "car": "#8fb8de",
    "truck": "#5a7fa8",
    "construction_vehicle": "#c9a66b",
    "bus": "#3f5f8a",
    "trailer": "#7d8fa3",
    "barrier": "#9e9e9e",
    "motorcycle": "#b48ccf",
    "bicycle": "#d3a0e0",
    "pedestrian": "#f0a04b",
    "traffic_cone": "#e8d44d",
}
"""Face colour of an agent box per AGENT_CLASSES name."""
TOP_AGENTS = 6
"""Agents listed in the attention / risk strip (most attended first)."""


@dataclasses.dataclass
class PanelFrame:
    """What one planner's panel shows at one keyframe (geometry in that keyframe's ego frame).

    Attributes:
        frame: the observation the planner saw (map, agents, ego status).
        keyframe: index of the keyframe in its episode, from 0.
        speed: ego speed (m/s).
        plan: (T, 2) the chosen plan; None on an episode's last frame (no plan made there).
        modes: (M, T, 2) the other plan modes of the chosen command (None for planners without modes).
        mode_scores: (M,) their scores (logits), shading the faint modes.
        attention: (N',) the chosen mode's plan-to-agent attention over the model's agent tokens (None: no model).
        attention_xy: (N', 2) the tokens' centres; where `on_boxes`, token i is the frame's agent i (object mode).
        risk: (N',) the chosen mode's MRSA risk over the same tokens (None when the model has no MRSA).
        on_boxes: the tokens are the frame's agents, in order (object mode); else detections (camera mode).
        note: why attention or risk are missing ("builtin planner", "no MRSA"), shown in the strip.
        ended: "" while driving; on an episode's last frame how it ended ("collision: vehicle", "route completed",
            "time-out").
    """

    frame: Frame
    keyframe: int
    speed: float
    plan: np.ndarray | None = None
    modes: np.ndarray | None = None
    mode_scores: np.ndarray | None = None
    attention: np.ndarray | None = None
    attention_xy: np.ndarray | None = None
    risk: np.ndarray | None = None
    on_boxes: bool = True
    note: str = ""
    ended: str = ""


def replay_length(columns: Sequence[Sequence[PanelFrame]]) -> int:
    """Frames of a replay: the longest column's keyframes."""
    return max((len(c) for c in columns), default=0)


def render_panel(panel: PanelFrame, name: str) -> np.ndarray:
    """One panel as an (H, W, 3) uint8 image of PANEL_SIZE."""
    width, height = PANEL_SIZE
    fig = plt.figure(figsize=(width / _DPI, height / _DPI), dpi=_DPI)
    try:
        ax = fig.add_axes((0.02, 0.25, 0.96, 0.64))
        _draw_scene(ax, panel)
        crashed = panel.ended.startswith("collision")
        head = f"{name}\nkeyframe {panel.keyframe}   {panel.speed:4.1f} m/s"
        fig.text(0.5, 0.985, head, ha="center", va="top", fontsize=10)
        if panel.ended:
            label = ("X " + panel.ended.upper()) if crashed else f"ended: {panel.ended}"
            fig.text(0.5, 0.905, label, ha="center", va="center", fontsize=10, color="#c00000" if crashed else "k",
                     fontweight="bold" if crashed else "normal")  # fmt: skip
        _draw_strip(fig.add_axes((0.12, 0.04, 0.84, 0.16)), panel)
        fig.canvas.draw()
        image = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    finally:
        plt.close(fig)
    return image


def _draw_scene(ax: plt.Axes, panel: PanelFrame) -> None:
    """The BEV: plots.draw_bev for map, ego and plans; agents re-drawn coloured by class, outlined by attention."""
    frame = panel.frame
    plots.draw_bev(ax, frame, plans=panel.modes, plan_scores=panel.mode_scores, chosen=panel.plan)
    weights = _unit_max(panel.attention)
    bev = frame.agent_boxes[:, [BoxIndex.X, BoxIndex.Y, BoxIndex.LENGTH, BoxIndex.WIDTH, BoxIndex.YAW]]
    box_weights = weights if panel.on_boxes and weights is not None and len(weights) == len(bev) else None
    for i, corners in enumerate(geometry.box_corners(bev)):
        face = CLASS_COLORS.get(AGENT_CLASSES[int(frame.agent_class[i])], "#bbbbbb")
        w = 0.0 if box_weights is None else float(box_weights[i])
        edge, lw = ((0.85, 0.0, 0.0, 0.35 + 0.65 * w), 0.6 + 2.6 * w) if w > 0.05 else ("k", 0.5)
        ax.add_patch(PolygonPatch(np.stack(plots._screen(corners), -1), closed=True, fc=face, ec=edge, lw=lw,
                                  zorder=3.5))  # fmt: skip
    if weights is not None and box_weights is None and panel.attention_xy is not None and len(weights):
        sx, sy = plots._screen(np.asarray(panel.attention_xy))  # camera mode: rings on the detections
        ax.scatter(sx, sy, s=20 + 180 * weights, facecolors="none", edgecolors="#d00000", linewidths=1.2, zorder=3.6)
    if panel.risk is not None and len(panel.risk) and float(np.max(panel.risk)) > 0 and panel.attention_xy is not None:
        sx, sy = plots._screen(np.asarray(panel.attention_xy)[int(np.argmax(panel.risk))])
        ax.scatter([sx], [sy], marker="x", s=60, color="#6a00a8", linewidths=2.0, zorder=3.7)


def _draw_strip(ax: plt.Axes, panel: PanelFrame) -> None:
    """Attention and risk (chosen mode) of the most attended agents, as bars; or the note saying why there are none."""
    ax.tick_params(labelsize=7)
    if panel.attention is None or not len(panel.attention):
        ax.set_axis_off()
        ax.text(0.5, 0.5, panel.note or "no agents", ha="center", va="center", fontsize=9, transform=ax.transAxes)
        return
    attention = np.asarray(panel.attention, float)
    top = np.argsort(-attention, kind="stable")[:TOP_AGENTS]
    x = np.arange(len(top))
    ax.bar(x - 0.2, attention[top], width=0.4, color="#d62728", label="attention")
    if panel.risk is not None:
        ax.bar(x + 0.2, np.asarray(panel.risk, float)[top], width=0.4, color="#6a00a8", label="MRSA risk")
    ax.set_xticks(x, [_agent_label(panel, int(i)) for i in top])
    ax.set_ylim(0.0, 1.0)
    ax.set_yticks([0.0, 0.5, 1.0])
    ax.legend(loc="upper right", fontsize=6, ncols=2, frameon=False)
    title = "chosen mode, last layer" + (f"; {panel.note}" if panel.note else "")
    ax.set_title(title, fontsize=7, loc="left", pad=2)


def _agent_label(panel: PanelFrame, index: int) -> str:
    """An agent token's label: the track id of the frame's agent (object mode) or its detection index."""
    ids = panel.frame.agent_track_id
    return f"#{int(ids[index])}" if panel.on_boxes and index < len(ids) else f"d{index}"


def _unit_max(values: np.ndarray | None) -> np.ndarray | None:
    """Values scaled to [0, 1] by their maximum (None stays None)."""
    if values is None:
        return None
    values = np.clip(np.asarray(values, float), 0.0, None)
    return values / max(float(values.max(initial=0.0)), 1e-9)


def compose_frames(columns: Sequence[Sequence[PanelFrame]], names: Sequence[str]) -> list[np.ndarray]:
    """The replay's frames, each (H, n x W, 3) uint8: column j shows columns[j][min(i, len - 1)] at frame i, so a
    finished episode stays on its last keyframe (the very same pixels, rendered once)."""
    if len(columns) != len(names):
        raise ValueError(f"replay: expected one name per column, got {len(names)} names for {len(columns)} columns")
    if any(not c for c in columns):
        raise ValueError("replay: every column needs at least one keyframe")
    cache: dict[tuple[int, int], np.ndarray] = {}
    out = []
    for i in range(replay_length(columns)):
        row = []
        for j, (column, name) in enumerate(zip(columns, names)):
            k = min(i, len(column) - 1)
            if (j, k) not in cache:
                cache[(j, k)] = render_panel(column[k], name)
            row.append(cache[(j, k)])
        out.append(np.concatenate(row, axis=1))
    return out


def write_gif(frames: Sequence[np.ndarray], path: str | os.PathLike, fps: int = 4) -> Path:
    """An animated GIF (looping) of (H, W, 3) uint8 frames, written atomically.

    All frames share one palette (taken from the first, middle and last frame), so equal pixels stay equal.
    """
    from PIL import Image

    if not frames:
        raise ValueError("write_gif: expected at least one frame")
    if fps < 1:
        raise ValueError(f"--fps: expected an integer >= 1, got {fps}")
    sample = np.concatenate([frames[0], frames[len(frames) // 2], frames[-1]], axis=0)
    palette = Image.fromarray(sample).quantize(colors=255, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
    images = [Image.fromarray(f).quantize(palette=palette, dither=Image.Dither.NONE) for f in frames]
    buffer = io.BytesIO()
    images[0].save(buffer, format="GIF", save_all=True, append_images=images[1:], duration=round(1000 / fps),
                   loop=0, optimize=False, disposal=1)  # fmt: skip
    with atomic_open(path, "wb") as handle:
        handle.write(buffer.getvalue())
    return Path(path)


def write_replay(
    columns: Sequence[Sequence[PanelFrame]], names: Sequence[str], path: str | os.PathLike, fps: int = 4
) -> Path:
    """compose_frames + write_gif: the side-by-side replay GIF of recorded drives, one column per drive."""
    return write_gif(compose_frames(columns, names), path, fps)
