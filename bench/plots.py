"""Figures of a bench run. Each helper draws on the `Axes` it is given; nothing here shows a window."""

from __future__ import annotations

import numpy as np

from vislam.bench import metrics
from vislam.core import se3

COLOURS = {"ground truth": "black", "reference": "black", "deadreckon": "tab:gray", "ekf": "tab:blue", "ekf_invariant": "tab:cyan", "ekf_standard": "tab:cyan",
           "isam2": "tab:orange", "isam2 smoothed": "tab:red"}


def trajectories_top_down(ax, poses: dict[str, np.ndarray], landmarks: dict[str, np.ndarray]) -> None:
    """x-y paths of every trajectory, with each backend's landmarks as dots."""
    for name, pts in landmarks.items():
        if len(pts):
            ax.scatter(pts[:, 0], pts[:, 1], s=1, alpha=0.25, color=COLOURS.get(name, None), label=f"{name} landmarks")
    for name, T in poses.items():
        ax.plot(T[:, 0, 3], T[:, 1, 3], lw=1.6 if name in ("ground truth", "reference") else 1.2,
                ls="--" if name in ("ground truth", "reference") else "-", color=COLOURS.get(name, None), label=name)
    # Frame the trajectories (far landmarks would shrink them to a dot), equal scale on both axes.
    xy = np.concatenate([T[:, :2, 3] for T in poses.values()])
    centre = (xy.min(0) + xy.max(0)) / 2
    half = 0.6 * max(np.ptp(xy[:, 0]), np.ptp(xy[:, 1]), 10.0)
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title("Trajectories (top-down) and landmarks")
    ax.legend(fontsize=7, markerscale=6, loc="best")


def error_vs_distance(ax, ref: np.ndarray, curves: dict[str, tuple[np.ndarray, np.ndarray]], ref_label: str) -> None:
    """Position error after 4-DoF alignment against travelled distance along ``ref``; ``curves``: name ->
    (the rows of ``ref`` a trajectory covers, its poses there)."""
    dist = metrics.travelled(ref)
    for name, (rows, T) in curves.items():
        e = np.linalg.norm(metrics.aligned(T, ref[rows], "4dof")[:, :3, 3] - ref[rows, :3, 3], axis=1)
        ax.plot(dist[rows], e, color=COLOURS.get(name, None), label=name)
    ax.set_xlabel("travelled distance [m]")
    ax.set_ylabel("position error [m]")
    ax.set_title(f"Position error vs {ref_label} (4-DoF aligned)")
    ax.legend(fontsize=8)


def envelope(axes, t: np.ndarray, ekf: np.ndarray, cov: np.ndarray, smoother: np.ndarray, name: str) -> None:
    """EKF-minus-smoother error ``log(T_sm^-1 T_ekf)`` per component against the EKF's 3-sigma; ``name``
    labels the EKF (or the estimate in its place)."""
    e = se3.log(se3.inverse(smoother) @ ekf)
    sig = 3.0 * np.sqrt(np.maximum(np.diagonal(cov, axis1=1, axis2=2), 0.0))
    labels = ["x [m]", "y [m]", "z [m]", "roll [rad]", "pitch [rad]", "yaw [rad]"]
    for ax, i in zip(axes, (0, 1, 2, 5)):
        ax.fill_between(t, -sig[:, i], sig[:, i], color="tab:blue", alpha=0.2, label=f"{name} ±3σ")
        ax.plot(t, e[:, i], color="tab:red", lw=1, label=f"{name} − iSAM2 online")
        ax.set_ylabel(labels[i])
    axes[0].set_title(f"{name} 3σ envelope vs {name}−smoother difference (body frame)")
    axes[0].legend(fontsize=7, loc="upper left")
    axes[-1].set_xlabel("time [s]")


def runtime(ax_frame, ax_cum, t: np.ndarray, seconds: dict[str, np.ndarray]) -> None:
    for name, s in seconds.items():
        ax_frame.plot(t, 1e3 * s, lw=0.8, color=COLOURS.get(name, None), label=name)
        ax_cum.plot(t, np.cumsum(s), color=COLOURS.get(name, None), label=name)
    ax_cum.plot(t, t - t[0], "k:", lw=1, label="real time")
    ax_frame.set_yscale("log")
    ax_frame.set_ylabel("per-frame time [ms]")
    ax_frame.set_title("Runtime per frame and cumulative")
    ax_frame.legend(fontsize=8)
    ax_cum.set_ylabel("cumulative [s]")
    ax_cum.set_xlabel("data time [s]")
    ax_cum.legend(fontsize=8)


def landmark_histogram(ax, distances: np.ndarray, name: str) -> None:
    d = distances[distances > 0]
    if d.size:
        bins = np.logspace(np.log10(max(d.min(), 1e-4)), np.log10(d.max() * 1.01), 40)
        ax.hist(d, bins=bins, color="tab:purple")
        ax.set_xscale("log")
        ax.axvline(np.median(d), color="k", ls="--", label=f"median {np.median(d):.3g} m")
        ax.legend(fontsize=8)
    ax.set_xlabel(f"|m_{name} − m_iSAM2| [m]")
    ax.set_ylabel("landmarks")
    ax.set_title(f"Landmark difference, {name} vs iSAM2 (common ids)")


def d2_over_time(ax, t: np.ndarray, d2: np.ndarray, lower: float, upper: float, dof: int, name: str) -> None:
    ax.semilogy(t, np.maximum(d2, 1e-6), color="tab:blue", lw=0.8, label=f"d² {name} vs iSAM2 online")
    ax.axhline(lower, color="k", ls=":", label=f"χ²({dof}) 2.5%/97.5%")
    ax.axhline(upper, color="k", ls=":")
    ax.axhline(dof, color="tab:green", ls="--", lw=1, label=f"expected {dof}")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("d²")
    ax.set_title(f"Pose d² of the {name} against the smoother's online estimate")
    ax.legend(fontsize=8)


def anees(ax, t: np.ndarray, values: dict[str, np.ndarray], lower: float, upper: float, runs: int,
          landmark_range_m: float | None = None) -> None:
    for name, v in values.items():
        ax.semilogy(t, v, lw=1, label=name)
    ax.axhline(lower, color="k", ls=":", label=f"95% bounds, N={runs}")
    ax.axhline(upper, color="k", ls=":")
    ax.axhline(6, color="0.5", ls="--", lw=1, label="expected (6)")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("ANEES (pose, 6 dof)")
    seen = "" if landmark_range_m is None else f", landmarks seen up to {landmark_range_m:g} m"
    ax.set_title(f"Monte Carlo ANEES against ground truth{seen}")
    ax.legend(fontsize=8)
