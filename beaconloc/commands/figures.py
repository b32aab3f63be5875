"""PNG figures like the paper's Figs. 11-14: true vs estimated trajectory, and the
standard deviation of x, y, theta per step (blue, green, red, as in the paper)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol

import numpy as np


class FigureCase(Protocol):
    """What a figure needs of a case of ``reproduce`` (its ``Case``)."""

    @property
    def key(self) -> str: ...
    @property
    def figure(self) -> str: ...
    @property
    def landmarks(self) -> int: ...
    @property
    def particles(self) -> int: ...
    @property
    def beacons(self) -> bool: ...


FIGURE_FILES = {
    "t2-800": "fig13_landmarks20_particles800.png",
    "t2-2000": "fig14_landmarks20_particles2000.png",
    "f11-100-2000": "fig11a_landmarks100_particles2000.png",
    "f11-100-1000": "fig11c_landmarks100_particles1000.png",
    "f11-30-1000": "fig11d_landmarks30_particles1000.png",
}


def _panel(ax_traj: Any, ax_std: Any, trace: dict[str, Any], title: str) -> None:
    from matplotlib.patches import Circle

    truth = np.asarray(trace["truth"])
    mean = np.asarray(trace["mean"])
    std = np.asarray(trace["std"])
    lm = np.asarray(trace["landmarks"])
    err = np.hypot(*(mean[:, :2] - truth[:, :2]).T)
    ax_traj.plot(truth[:, 0], truth[:, 1], color="tab:blue", lw=1.0, label="true")
    ax_traj.plot(mean[:, 0], mean[:, 1], color="tab:red", lw=0.8, label="PF estimate")
    ax_traj.scatter(lm[:, 0], lm[:, 1], marker="D", s=14, color="k", label="landmarks")
    for bx, by, br in trace["beacons"]:
        ax_traj.add_patch(Circle((bx, by), br, fill=False, color="tab:cyan", lw=1.0))
    xmin, ymin, xmax, ymax = trace["room"]
    ax_traj.set_xlim(xmin - 0.5, xmax + 0.5)
    ax_traj.set_ylim(ymin - 0.5, ymax + 0.5)
    ax_traj.set_aspect("equal")
    ax_traj.set_title(f"{title}, seed 0: mean error {err.mean():.3f} m", fontsize=9)
    ax_traj.legend(fontsize=6, loc="upper right")
    t = np.arange(len(std))
    ax_std.plot(t, std[:, 0], color="tab:blue", lw=0.7, label="σx (m)")
    ax_std.plot(t, std[:, 1], color="tab:green", lw=0.7, label="σy (m)")
    ax_std.plot(t, std[:, 2], color="tab:red", lw=0.7, label="σθ (rad)")
    ax_std.set_yscale("log")
    ax_std.set_ylim(1e-4, 20.0)
    ax_std.set_xlabel("time step")
    ax_std.set_title("standard deviation of the pose estimate", fontsize=9)
    ax_std.legend(fontsize=6)


def write_figures(
    traces: dict[tuple[str, str], dict[str, Any]], cases: tuple[FigureCase, ...], out: Path
) -> list[Path]:
    """One PNG per figure of the paper: rows are the strategies (and beacon settings)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups: dict[str, list[tuple[str, str]]] = {}
    for c in cases:
        group = c.key.rsplit("-", 1)[0] if c.key.startswith("t2-") else c.key
        for s in ("paper", "full"):
            if (c.key, s) in traces:
                label = f"{s}, {'with' if c.beacons else 'without'} beacons"
                groups.setdefault(group, []).append((c.key, s + "|" + label))
    written = []
    for group, panels in groups.items():
        fig, axes = plt.subplots(len(panels), 2, figsize=(11, 3.6 * len(panels)), squeeze=False)
        for row, (key, tagged) in enumerate(panels):
            strategy, label = tagged.split("|")
            case = next(c for c in cases if c.key == key)
            _panel(
                axes[row, 0],
                axes[row, 1],
                traces[(key, strategy)],
                f"{case.figure}-like, {case.landmarks} lm, {case.particles} particles, {label}",
            )
        fig.tight_layout()
        path = out / FIGURE_FILES.get(group, f"{group}.png")
        fig.savefig(path, dpi=90)
        plt.close(fig)
        written.append(path)
    return written
