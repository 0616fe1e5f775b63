"""One drawing of the patrol arena, shared by the env's renderer, the PettingZoo view, the
evaluation's pictures and the report's figures (matplotlib, no screen needed)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Rectangle

from safe_marl.envs.config import PatrolConfig

#: one colour per agent, repeated past ten
AGENT_COLOURS = (
    "tab:blue",
    "tab:orange",
    "tab:green",
    "tab:red",
    "tab:purple",
    "tab:brown",
    "tab:pink",
    "tab:gray",
    "tab:olive",
    "tab:cyan",
)


def draw_arena(
    ax: Axes, cfg: PatrolConfig, obstacle_position: Sequence, obstacle_radius: Sequence
) -> None:
    """The wall, the obstacles with the dashed ring an agent's centre must stay outside
    (obstacle radius + agent radius + ``d_s``) and the numbered check-in points."""
    h = cfg.arena_half_size
    ax.add_patch(Rectangle((-h, -h), 2 * h, 2 * h, fill=False, edgecolor="black", lw=2))
    for (x, y), r in zip(np.asarray(obstacle_position)[:, :2], obstacle_radius, strict=True):
        ax.add_patch(Circle((x, y), r, facecolor="dimgray", edgecolor="black"))
        ax.add_patch(
            Circle(
                (x, y),
                r + cfg.agent_radius + cfg.d_s,
                fill=False,
                edgecolor="dimgray",
                linestyle="--",
                lw=1,
            )
        )
    side = 0.06 * h
    for k, (x, y) in enumerate(p[:2] for p in cfg.checkin_points):
        ax.add_patch(
            Rectangle(
                (x - side / 2, y - side / 2),
                side,
                side,
                facecolor="gold",
                edgecolor="black",
                lw=0.8,
            )
        )
        ax.text(x, y + 0.8 * side, str(k + 1), ha="center", va="bottom", fontsize=8)
    ax.set_xlim(-1.05 * h, 1.05 * h)
    ax.set_ylim(-1.05 * h, 1.05 * h)
    ax.set_aspect("equal")


def draw_agents(
    ax: Axes, cfg: PatrolConfig, positions: Sequence, targets: Sequence | None = None
) -> None:
    """Each agent as a disc of its colour, and its current target as a cross joined to it."""
    positions = np.asarray(positions)[:, :2]
    for i, (x, y) in enumerate(positions):
        colour = AGENT_COLOURS[i % len(AGENT_COLOURS)]
        if targets is not None:
            tx, ty = np.asarray(targets)[i, :2]
            ax.plot([x, tx], [y, ty], color=colour, linestyle=":", lw=1)
            ax.plot([tx], [ty], marker="x", color=colour, markersize=8, mew=2)
        ax.add_patch(Circle((x, y), cfg.agent_radius, facecolor=colour, edgecolor="black"))


def rgb_frame(
    cfg: PatrolConfig,
    obstacle_position: Sequence,
    obstacle_radius: Sequence,
    positions: Sequence,
    targets: Sequence | None = None,
    pixels: int = 256,
) -> np.ndarray:
    """The arena and its agents as an ``[pixels, pixels, 3]`` ``uint8`` image."""
    fig = Figure(figsize=(4, 4), dpi=pixels / 4)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_axes((0.02, 0.02, 0.96, 0.96))
    ax.set_axis_off()
    draw_arena(ax, cfg, obstacle_position, obstacle_radius)
    draw_agents(ax, cfg, positions, targets)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()
