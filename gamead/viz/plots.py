"""Pictures: BEV scenes with plans and forecasts, attention heatmaps per plan mode, risk matrices, training curves.

Every function draws with matplotlib's Agg backend (no screen) and writes a PNG atomically when given a path. BEV plots
draw the canonical ego frame with x (forward) pointing up and y (left) pointing left, as a driver sees the road.
"""

from __future__ import annotations

import io
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Polygon as PolygonPatch

from gamead import geometry
from gamead.io import atomic_open
from gamead.types import EGO_LENGTH, EGO_WIDTH, MAP_CLASSES, BoxIndex, Frame

MAP_COLORS = {"divider": "#9a9a9a", "ped_crossing": "#4a90d9", "boundary": "#303030"}
COMMAND_COLORS = ("#d95f02", "#7570b3", "#1b9e77")  # RIGHT, LEFT, STRAIGHT


def _screen(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Canonical (x forward, y left) -> plot axes (horizontal = -y, vertical = x)."""
    return -xy[..., 1], xy[..., 0]


def save_figure(fig: plt.Figure, path: str | os.PathLike, dpi: int = 110) -> Path:
    """Write a figure as PNG atomically and close it."""
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    with atomic_open(path, "wb") as handle:
        handle.write(buffer.getvalue())
    return Path(path)


def draw_bev(
    ax: plt.Axes,
    frame: Frame,
    plans: np.ndarray | None = None,
    plan_scores: np.ndarray | None = None,
    chosen: np.ndarray | None = None,
    motion: np.ndarray | None = None,
    motion_scores: np.ndarray | None = None,
    highlight: np.ndarray | None = None,
    extent: tuple[float, float, float, float] = (-15.0, 45.0, -25.0, 25.0),
    title: str | None = None,
) -> None:
    """One BEV scene on `ax`.

    Args:
        frame: the keyframe (map polylines, agent boxes, GT ego future).
        plans: (P, T, 2) candidate plans of the chosen command, drawn thin; plan_scores (P,) shade them.
        chosen: (T, 2) the executed plan, drawn thick.
        motion: (N, A, T, 2) agent forecasts (most likely mode solid, others faint); motion_scores (N, A).
        highlight: (N,) weights in [0, 1] (e.g. attention or top-M membership); high values are drawn red.
        extent: x_min, x_max, y_min, y_max in metres (ego frame).
    """
    x0, x1, y0, y1 = extent
    for poly, cls in zip(frame.map_polylines, frame.map_class):
        name = MAP_CLASSES[int(cls)]
        ax.plot(*_screen(poly), color=MAP_COLORS[name], lw=1.6 if name == "boundary" else 1.0, zorder=1)
    boxes = frame.agent_boxes
    weights = np.zeros(len(boxes)) if highlight is None else np.clip(np.asarray(highlight, float), 0, 1)
    bev = boxes[:, [BoxIndex.X, BoxIndex.Y, BoxIndex.LENGTH, BoxIndex.WIDTH, BoxIndex.YAW]]
    for box, w in zip(geometry.box_corners(bev), weights):
        face = (0.85, 0.15 + 0.6 * (1 - w), 0.15 + 0.6 * (1 - w)) if w > 0 else (0.6, 0.75, 0.9)
        ax.add_patch(PolygonPatch(np.stack(_screen(box), -1), closed=True, fc=face, ec="k", lw=0.6, zorder=3))
    if motion is not None and len(motion):
        best = np.zeros(motion.shape[:1], int) if motion_scores is None else np.argmax(motion_scores, -1)
        for n in range(motion.shape[0]):
            for a in range(motion.shape[1]):
                alpha, lw = (0.9, 1.0) if a == best[n] else (0.2, 0.6)
                ax.plot(*_screen(motion[n, a]), color="#1f77b4", alpha=alpha, lw=lw, zorder=2)
    ego = geometry.box_corners(np.array([0.0, 0.0, EGO_LENGTH, EGO_WIDTH, 0.0]))
    ax.add_patch(PolygonPatch(np.stack(_screen(ego), -1), closed=True, fc="#2ca02c", ec="k", lw=0.8, zorder=4))
    gt = frame.ego_future[frame.ego_future_mask]
    ax.plot(*_screen(np.vstack([[0, 0], gt])), "k--", lw=1.2, label="GT", zorder=5)
    if plans is not None:
        shade = np.ones(len(plans)) if plan_scores is None else _unit(plan_scores)
        for plan, s in zip(plans, shade):
            ax.plot(*_screen(np.vstack([[0, 0], plan])), color="#ff7f0e", alpha=0.25 + 0.6 * s, lw=0.8, zorder=5)
    if chosen is not None:
        ax.plot(*_screen(np.vstack([[0, 0], chosen])), color="#d62728", lw=2.2, label="plan", zorder=6)
    ax.set_xlim(-y1, -y0)
    ax.set_ylim(x0, x1)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    if title:
        ax.set_title(title, fontsize=9)


def _unit(values: np.ndarray) -> np.ndarray:
    values = np.asarray(values, float)
    span = values.max() - values.min() if values.size else 0.0
    return (values - values.min()) / span if span > 0 else np.ones_like(values)


def plot_bev(frame: Frame, path: str | os.PathLike, **kwargs) -> Path:
    """draw_bev on a new figure, saved to `path`."""
    fig, ax = plt.subplots(figsize=(5, 6))
    draw_bev(ax, frame, **kwargs)
    ax.legend(loc="lower right", fontsize=7)
    return save_figure(fig, path)


def plot_attention(
    panels: Mapping[str, np.ndarray], path: str | os.PathLike, agent_labels: Sequence[str] | None = None
) -> Path:
    """Attention heatmaps, one panel per model: (P, N) weights of each plan mode (rows) over agents (columns).

    The paper's Fig. 4 compares GameAD's sparse, mode-differentiated rows with SparseDrive's dispersed ones.
    """
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.2), squeeze=False)
    vmax = max(float(np.max(a)) if np.size(a) else 0.0 for a in panels.values()) or 1.0
    for ax, (name, attn) in zip(axes[0], panels.items()):
        image = ax.imshow(np.asarray(attn), aspect="auto", cmap="magma", vmin=0.0, vmax=vmax)
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("agent")
        ax.set_ylabel("plan mode")
        if agent_labels is not None and len(agent_labels) <= 40:
            ax.set_xticks(range(len(agent_labels)), agent_labels, rotation=90, fontsize=6)
    fig.colorbar(image, ax=axes[0].tolist(), shrink=0.8, label="attention")
    return save_figure(fig, path)


def plot_risk_matrix(
    risk: np.ndarray, path: str | os.PathLike, title: str = "ego-agent risk R (plan mode x agent)"
) -> Path:
    """The MRSA risk matrix R (P, N) as a heatmap with the top agent of each mode marked."""
    risk = np.asarray(risk, float)
    fig, ax = plt.subplots(figsize=(5, 3.2))
    image = ax.imshow(risk, aspect="auto", cmap="viridis", vmin=0.0, vmax=max(float(risk.max(initial=0.0)), 1e-6))
    if risk.size:
        top = risk.argmax(1)
        ax.scatter(top, np.arange(len(top)), marker="x", color="red", s=14, label="max-risk agent")
        ax.legend(loc="upper right", fontsize=7)
    ax.set_xlabel("agent")
    ax.set_ylabel("plan mode")
    ax.set_title(title, fontsize=9)
    fig.colorbar(image, ax=ax, shrink=0.8)
    return save_figure(fig, path)


def plot_curves(curves: Mapping[str, Sequence[tuple[int, float]]], path: str | os.PathLike, title: str = "") -> Path:
    """Training curves: name -> [(step, value), ...], one line each, log-scaled when all values are positive."""
    fig, ax = plt.subplots(figsize=(5.5, 3.5))
    positive = True
    for name, points in curves.items():
        if not points:
            continue
        steps, values = zip(*points)
        positive &= min(values) > 0
        ax.plot(steps, values, label=name, lw=1.2)
    if positive and curves:
        ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    return save_figure(fig, path)
