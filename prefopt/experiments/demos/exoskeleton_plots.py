r"""Plots of the ``prefopt demo`` gait-tuning session (matplotlib ``Figure``, Agg).

Each function writes one PNG into ``out`` and returns its file name.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle
from torch import Tensor

__all__ = [
    "plot_gait_trajectories",
    "plot_parameter_slices",
    "plot_trial_sequence",
    "plot_zmp_path",
]

_UNITS = ("m", "s", "m", "m", "deg", "deg")


def plot_parameter_slices(
    out: Path,
    subject: Any,
    model: Any,
    x_rec: Tensor,
    x_star: Tensor,
    *,
    star_label: str = "optimum",
) -> str:
    """Utility along each parameter through the recommended gait (true and posterior).

    Args:
        out: Output folder.
        subject: The :class:`~prefopt.robots.ExoskeletonUtility`.
        model: The final (batch of one) preference model.
        x_rec: `6` recommended normalized gait; x_star: `6` the subject's optimum.
        star_label: Legend of ``x_star`` (naming how it was found).

    Returns:
        The file name.
    """
    from prefopt.robots import GAIT_BOUNDS, GAIT_GRID_SIZES, GAIT_PARAMETER_NAMES
    from prefopt.robots.gait_parameters import (
        indices_to_normalized,
        normalized_to_indices,
    )

    fig = Figure(figsize=(13, 6.5))
    base = normalized_to_indices(x_rec)
    lo, hi = GAIT_BOUNDS
    phys = lambda x, j: float(lo[j]) + x * float(hi[j] - lo[j])  # noqa: E731
    for j, name in enumerate(GAIT_PARAMETER_NAMES):
        k = base.expand(GAIT_GRID_SIZES[j], 6).clone()
        k[:, j] = torch.arange(GAIT_GRID_SIZES[j])
        X = indices_to_normalized(k)  # n_j x 6
        truth = subject(X).numpy()
        with torch.no_grad():
            post = model.posterior(X.unsqueeze(0))
            mean = post.mean.reshape(-1).numpy()
            sd = post.variance.clamp_min(0).sqrt().reshape(-1).numpy()
        xs = phys(X[:, j].numpy(), j)
        ax = fig.add_subplot(2, 3, j + 1)
        ax.plot(xs, truth, "o-", color="k", ms=3, label="true utility")
        ax.set_xlabel(f"{name} ({_UNITS[j]})")
        ax.axvline(phys(float(x_rec[j]), j), color="tab:red", ls="--", label="recommended")
        ax.axvline(phys(float(x_star[j]), j), color="tab:green", ls=":", label=star_label)
        tw = ax.twinx()
        tw.plot(xs, mean, color="tab:blue", label="posterior mean")
        tw.fill_between(xs, mean - sd, mean + sd, color="tab:blue", alpha=0.15)
        tw.tick_params(axis="y", colors="tab:blue", labelsize=7)
        if j % 3 == 0:
            ax.set_ylabel("true utility")
        if j == 0:
            h1, l1 = ax.get_legend_handles_labels()
            h2, l2 = tw.get_legend_handles_labels()
            ax.legend(h1 + h2, l1 + l2, fontsize=7, loc="lower left")
    fig.suptitle(
        "Utility along each gait parameter through the recommended gait "
        "(posterior mean ± sd on the right axis)"
    )
    fig.tight_layout()
    fig.savefig(out / "utility_by_parameter.png", dpi=100)
    return "utility_by_parameter.png"


def plot_trial_sequence(
    out: Path, frame: pd.DataFrame, u_star: float, *, star_label: str = "optimum"
) -> str:
    """Utility of each executed gait and of the incumbent against the trial.

    ``star_label`` is the legend of the subject's optimum ``u_star``.
    """
    fig = Figure(figsize=(8, 4))
    ax = fig.add_subplot(1, 1, 1)
    ax.plot(frame.trial, frame.utility, "o-", label="executed gait")
    ax.step(
        frame.trial,
        frame.incumbent_utility,
        where="mid",
        color="tab:orange",
        label="incumbent (posterior-mean best)",
    )
    sug = frame[frame.suggestion.astype(str).str.len() > 0]
    ax.plot(
        sug.trial,
        sug.utility,
        "k^",
        ms=7,
        mfc="none",
        label="subject suggested a change",
    )
    ax.axhline(u_star, color="tab:green", ls=":", label=star_label)
    ax.set_xlabel("trial")
    ax.set_ylabel("true utility")
    ax.set_title("Gait trials")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "trial_sequence.png", dpi=100)
    return "trial_sequence.png"


def plot_gait_trajectories(out: Path, ev: Any) -> str:
    """Joint angles of the recommended gait over one step (stance and swing leg)."""
    fig = Figure(figsize=(11, 4))
    q = np.degrees(ev.joint_angles)
    for side, (offset, title) in enumerate(((0, "left (stance) leg"), (6, "right (swing) leg"))):
        ax = fig.add_subplot(1, 2, side + 1)
        for i in range(6):
            name = ev.joint_names[offset + i].split("_", 1)[1]
            ax.plot(ev.time, q[:, offset + i], label=name)
        ax.set_title(title)
        ax.set_xlabel("time (s)")
        ax.set_ylabel("joint angle (deg)")
        ax.legend(fontsize=7)
    fig.suptitle("Recommended gait: joint trajectories")
    fig.tight_layout()
    fig.savefig(out / "joint_trajectories.png", dpi=100)
    return "joint_trajectories.png"


def plot_zmp_path(out: Path, ev: Any, spec: Any) -> str:
    """ZMP path of the recommended gait in the stance-foot support polygon, with CoM."""
    fig = Figure(figsize=(6, 6))
    ax = fig.add_subplot(1, 1, 1)
    sx, sy = float(ev.gait.stance_sole[0]), float(ev.gait.stance_sole[1])
    ax.add_patch(
        Rectangle(
            (sx - spec.foot_length / 2, sy - spec.foot_width / 2),
            spec.foot_length,
            spec.foot_width,
            fill=False,
            lw=2,
            label="stance foot (support polygon)",
        )
    )
    ax.plot(ev.zmp[:, 0], ev.zmp[:, 1], "r.-", label="ZMP")
    ax.plot(ev.gait.com_ref[:, 0], ev.gait.com_ref[:, 1], "b--", label="CoM")
    ax.plot(
        ev.gait.swing_sole_ref[:, 0],
        ev.gait.swing_sole_ref[:, 1],
        "g:",
        label="swing sole",
    )
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"Recommended gait: ZMP margin {ev.margins['zmp'] * 1000:.1f} mm")
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=2)
    fig.tight_layout()
    fig.savefig(out / "zmp_path.png", dpi=100)
    return "zmp_path.png"
