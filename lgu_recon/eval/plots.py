"""PNG plots of trajectories and evaluation results.

Figures are built with :class:`matplotlib.figure.Figure` and rendered by the Agg canvas directly,
so pyplot and the global backend are never touched.  Axes follow the camera convention
(x right, y down, z forward): the top view is x–z, the side view is z–y with the y axis flipped
so that up is up.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from lgu_recon.eval.metrics import EvalResult
from lgu_recon.io.atomic import replacing
from lgu_recon.io.trajectory import Trajectory


def _save_png(fig: Figure, path_png: Path) -> None:
    """Render ``fig`` to ``path_png`` atomically."""
    FigureCanvasAgg(fig)
    with replacing(path_png) as tmp:
        fig.savefig(tmp, format="png", dpi=120)


def _figure(rows: int, cols: int, **kw) -> tuple[Figure, np.ndarray]:
    """An 11 x 5 inch figure of ``rows`` x ``cols`` axes with fixed margins that fit the titles,
    labels and legends drawn here (a layout engine, constrained or tight, costs 0.13 s of the
    0.34 s that a plot takes; a run draws two)."""
    fig = Figure(figsize=(11, 5))
    axes = fig.subplots(rows, cols, **kw)
    fig.subplots_adjust(left=0.07, right=0.98, bottom=0.1, top=0.86, wspace=0.25, hspace=0.12)
    return fig, axes


def _top_view(ax: Axes) -> None:
    """Label ``ax`` as a top view (x right, z forward) with equal axis scales."""
    ax.set_xlabel("x [m]")
    ax.set_ylabel("z [m]")
    ax.set_title("top view (x–z)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)


def plot_trajectory(
    path_png: Path, traj: Trajectory, keyframes: Trajectory | None = None, title: str = ""
) -> None:
    """Write a top view (x–z) and a side view (z–y, y down flipped to point up) of ``traj``.

    Args:
        path_png: output PNG file.
        traj: trajectory drawn as a line, its first pose marked.
        keyframes: optional poses drawn as dots.
        title: figure title.
    """
    fig, (top, side) = _figure(1, 2)
    p = traj.positions()
    top.plot(p[:, 0], p[:, 2], "-", color="tab:blue", lw=1.2, label="trajectory")
    side.plot(p[:, 2], p[:, 1], "-", color="tab:blue", lw=1.2)
    if len(p):
        top.plot(p[0, 0], p[0, 2], "o", color="tab:green", ms=7, label="start")
        side.plot(p[0, 2], p[0, 1], "o", color="tab:green", ms=7)
    if keyframes is not None:
        k = keyframes.positions()
        top.plot(k[:, 0], k[:, 2], ".", color="tab:orange", ms=5, label=f"keyframes ({len(k)})")
        side.plot(k[:, 2], k[:, 1], ".", color="tab:orange", ms=5)
    _top_view(top)
    top.legend(loc="best", fontsize=8)
    side.set_xlabel("z [m]")
    side.set_ylabel("y [m] (down)")
    side.set_title("side view (z–y)")
    side.set_aspect("equal", adjustable="datalim")
    side.invert_yaxis()
    side.grid(True, alpha=0.3)
    if title:
        fig.suptitle(title)
    _save_png(fig, path_png)


STATUS_COLOURS = {"keyframe": "tab:orange", "filled": "tab:blue", "registered": "tab:purple",
                  "lost": "tab:red"}


def plot_tracking(path_png: Path, status: list[str], confidence: list[float | None],
                  residual: list[float | None], title: str = "") -> None:
    """Per-frame tracking quality: edge confidence (top) and BA residual in working pixels
    (bottom) against the frame index, each frame coloured by its status; lost frames are red
    marks on the axis (they have neither figure).  ``status``, ``confidence`` and ``residual``
    hold one entry per input frame (None: no figure)."""
    fig, (top, bottom) = _figure(2, 1, sharex=True)
    idx = np.arange(len(status))
    for ax, values, label in ((top, confidence, "edge confidence"), (bottom, residual, "BA residual [px]")):
        v = np.array([np.nan if x is None else x for x in values], dtype=float)
        ax.plot(idx, v, "-", color="0.7", lw=0.8)
        for name, colour in STATUS_COLOURS.items():
            sel = np.array([s == name for s in status], dtype=bool)
            if not sel.any():
                continue
            if name == "lost":
                ax.plot(idx[sel], np.zeros(sel.sum()), "x", color=colour, ms=6,
                        label=f"lost ({sel.sum()})", clip_on=False)
            else:
                ax.plot(idx[sel], v[sel], "o", color=colour, ms=3, label=f"{name} ({sel.sum()})")
        ax.set_ylabel(label)
        ax.set_ylim(bottom=0)
        ax.grid(True, alpha=0.3)
    top.legend(loc="best", fontsize=8, ncols=4)
    bottom.set_xlabel("frame")
    if title:
        fig.suptitle(title)
    _save_png(fig, path_png)


def plot_eval(path_png: Path, result: EvalResult, ref: Trajectory) -> None:
    """Write the aligned estimate over the reference (top view) and the ATE along the path.

    Args:
        path_png: output PNG file.
        result: evaluation whose ``est_aligned``, ``ref_positions`` and ``errors`` are drawn.
        ref: the full reference trajectory (drawn in grey, including unmatched poses).
    """
    fig = Figure(figsize=(12, 5), layout="constrained")
    top, err = fig.subplots(1, 2, width_ratios=[1, 1.2])
    r = ref.positions()
    e = result.est_aligned
    top.plot(r[:, 0], r[:, 2], "-", color="0.55", lw=2.0, label="ground truth")
    top.plot(e[:, 0], e[:, 2], "-", color="tab:blue", lw=0.8, label=f"estimate ({result.align})")
    dots = top.scatter(e[:, 0], e[:, 2], c=result.errors, s=8, cmap="viridis", zorder=3)
    fig.colorbar(dots, ax=top, label="ATE [m]", shrink=0.8)
    _top_view(top)
    top.legend(loc="best", fontsize=8)
    travelled = np.concatenate(
        [[0.0], np.cumsum(np.linalg.norm(np.diff(result.ref_positions, axis=0), axis=1))]
    )
    err.plot(travelled, result.errors, "-", color="tab:red", lw=1.2, label="ATE")
    err.axhline(result.ate_rmse, color="k", ls="--", lw=1.0, label=f"RMSE {result.ate_rmse:.3f} m")
    err.set_xlabel("distance along ground truth [m]")
    err.set_ylabel("ATE [m]")
    err.set_title("absolute trajectory error along the path")
    err.set_ylim(bottom=0.0)
    err.grid(True, alpha=0.3)
    err.legend(loc="best", fontsize=8)
    fig.suptitle(
        f"ATE RMSE {result.ate_rmse:.3f} m over {result.path_length:.1f} m, "
        f"{result.matched} matched poses, {result.align} scale {result.scale:.4f}"
    )
    _save_png(fig, path_png)
