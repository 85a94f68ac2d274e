"""`report.md` and a self-contained `report.html` (figures embedded as base64 PNG) from metrics.json."""

from __future__ import annotations

import base64
import html
from pathlib import Path

from vislam.bench import provenance
from vislam.bench.plugin import EstimatorFailed


def _f(value, digits=3) -> str:
    if value is None:
        return "—"
    if isinstance(value, float):
        return f"{value:.{digits}g}" if abs(value) < 1e4 else f"{value:.0f}"
    return str(value)


def _percent(fraction) -> str:
    return "—" if fraction is None else f"{100 * fraction:.1f}%"


def _repaired(d: dict) -> str:
    """Frames the tracker repeated (`vislam.core.datasets.repeats`): "0", "91, repaired (2,345 tracks split
    off)" or "91, as recorded"."""
    n = d.get("repeated_frames")
    if not n:
        return _f(n)
    return f"{n}, repaired ({d['landmarks_split_off']:,} tracks split off)" if d.get("repeats_repaired") else f"{n}, as recorded"


def _armse(m: dict) -> str:
    return "—" if m.get("armse_m") is None else f"{_f(m['armse_m'])} ({m['armse_frames']})"


def _label(b: str, m: dict) -> str:
    """A row's name: the backend, with where a user's estimator failed, or the file a --compare row read."""
    if m.get("failed"):
        return f"{b} (failed {EstimatorFailed(b, **m['failed']).where})"
    return f"{b} ({Path(m['file']).name})" if m.get("file") else b


def tables(summary: dict) -> list[tuple[str, list[str], list[list[str]]]]:
    """(title, header, rows) of the report's tables."""
    overview, backends, comp, growth = [], [], [], []
    for name, d in summary["datasets"].items():
        overview.append([name, d["release"], _f(d["frames"]), _f(d["landmarks"]), _f(d["observations"]),
                         _f(d["duration_s"]), d["ground_truth"] or "none", _f(d.get("feature_stride", 1)),
                         _repaired(d)])
        for b, m in d["backends"].items():
            ms = m.get("frame_ms") or {}  # none for a --compare trajectory, or an estimator that failed at once
            backends.append([name, _label(b, m), _f(m["ate_m"]), _f(m["ate_se3_m"]), _f(m.get("ate_smoothed_m")), _armse(m),
                             _f(m["rpe_m"]), _f(m.get("nees_mean")), _f(m.get("nis_per_dof")), _f(m["runtime_s"]),
                             _f(ms.get("median")), _f(ms.get("p95")), _f(ms.get("max")), _f(m["real_time_factor"]),
                             _f(m["peak_rss_mb"], 4), _f(m["landmarks"])])
            if g := m.get("scaling"):
                growth.append([name, b, _f(g.get("frame_ms_first_tenth")), _f(g.get("frame_ms_last_tenth")),
                               _f(g.get("time_growth")), _f(g.get("rss_mb_first_tenth"), 4), _f(g.get("rss_mb_last_tenth"), 4)])
        c = d["comparison"]
        comp.append([name, c.get("estimator", "ekf"), _f(c["traj_rmse_m"]), _f(c["traj_max_m"]), _f(c["d2_median"]),
                     _f(c["d2_p95"]), _f(c["landmark_median_m"]), _percent(c["landmark_within_3sigma"]), _f(c["common_landmarks"])])
    tabs = [
        ("Datasets", ["dataset", "release", "frames", "landmarks", "observations", "duration [s]", "truth",
                      "feature stride", "repeated frames"], overview),
        ("Backends", ["dataset", "backend", "ATE 4-DoF [m]", "ATE SE(3) [m]", "ATE smoothed [m]", "ARMSE [m] (frames)",
                      "RPE [m]", "NEES",
                      "NIS/dof", "runtime [s]",
                      "median [ms]", "p95 [ms]", "max [ms]", "real-time ×", "peak RSS [MB]", "landmarks"], backends),
        ("Scaling: first against last tenth of the drive", ["dataset", "backend", "ms/frame, first tenth",
                                                             "ms/frame, last tenth", "growth ×", "RSS first tenth [MB]",
                                                             "RSS last tenth [MB]"], growth),
        ("EKF (or your estimator) vs iSAM2 (online)", ["dataset", "compared", "traj RMSE [m]", "traj max [m]", "pose d² median",
                                                       "pose d² p95", "landmark median [m]", "landmarks d²≤9", "common landmarks"], comp),
    ]
    fitted = [[name, " ".join(f"{v:.3g}" for v in c["process_noise"]), f"{c['pixel_sigma']:.3g}",
               " ".join(f"{v:.3g}" for v in c["velocity_bias"]),
               "yes" if c["converged"] else "NO", _f(c["iterations"]),
               ", ".join(k for k, ok in c["identifiable"].items() if not ok) or "—",
               f"{100 * c['outlier_fraction']:.2f}%; V " + " / ".join(f"{v:.2f}" for v in c.get("kernel_variance", {}).values())
               + f" → {c.get('robust_kernel') or 'as configured'}"]
              for name, d in summary["datasets"].items() if (c := d.get("calibration"))]
    tabs.append(scoreboard(summary))
    if fitted:
        tabs.insert(1, ("Noise fitted from the data (vislam calibrate)",
                        ["dataset", "process noise [dp; dθ] (m²/s, rad²/s)", "pixel σ [px]",
                         "velocity bias [v; ω] (m/s, rad/s)", "converged", "iterations",
                         "not identifiable", "pixel tail > 3σ (Gaussian 0.27%); asymptotic variance Huber / Geman–McClure → iSAM2 kernel"],
                        fitted))
    return tabs


NOTES = [
    "ATE: translation RMSE after position+yaw (4-DoF) or SE(3) alignment, of each pose right after its own "
    "frame (online); 'ATE smoothed' is iSAM2's final trajectory (4-DoF). RPE: translation RMSE over "
    "segments of a tenth of the path. Against a *reference* (kitti00-vo's VO poses) they measure agreement, not accuracy.",
    "ekf is the EKF as configured (compared with iSAM2 below unless --estimator ran your class to the end, which "
    "is then compared in its place); ekf_invariant (or ekf_standard) the other linearisation beside it. NEES: mean pose d² against the truth (6 expected); NIS/dof: the EKF's innovations "
    "against their covariance over the drive (1 expected).",
    "EKF vs iSAM2: d² = e^T P_ekf^-1 e per pose, e = log(T_isam2^-1 T_ekf), with iSAM2's online estimate "
    "(each pose right after its own frame). For a consistent EKF against an efficient smoother on the same data, d² lies "
    "stochastically below χ²(6) (the difference has covariance P_ekf − P_sm): median at most 5.35, 95th percentile at most 12.59. "
    "Landmarks: d² with the EKF's 3×3 covariance, below χ²(3): d² ≤ 9 for at least 97.1%.",
    "Runtime per frame is wall time of one `process` call (perf_counter); peak RSS is that of the backend's own process.",
]
COMPARED_NOTE = ("A row named with a file is a trajectory read with --compare (TUM, world_T_imu, matched by timestamp, "
                 "started at the estimates' first pose when it covers frame 0), scored on the frames it covers; it has no runtime.")
FAILED_NOTE = ("A row marked failed is your estimator's: it raised, so it is not scored; the frames it processed are in "
               "its files and the error in metrics.json.")


def notes(summary: dict) -> list[str]:
    rows = [m for d in summary["datasets"].values() for m in d["backends"].values()]
    return (NOTES + [COMPARED_NOTE] * any(m.get("file") for m in rows) + [FAILED_NOTE] * any(m.get("failed") for m in rows)
            + [robust_note(summary.get("config", {}), bool(summary.get("calibrated")))])


def robust_note(config: dict, calibrated: bool = False) -> str:
    """Where the EKF's and iSAM2's treatments of outliers differ in this bench, and why."""
    ekf, sm, noise = config.get("ekf", {}), config.get("isam2", {}), config.get("noise", {})
    p, k = ekf.get("chi2_probability"), sm.get("robust_k")
    kernel = {"huber": "Huber", "geman-mcclure": "Geman-McClure"}.get(sm.get("robust_kernel", "huber"), sm.get("robust_kernel"))
    gate, floor = sm.get("reprojection_probability"), sm.get("reprojection_floor_px")
    return (
        "Both backends see the same landmarks (one variable per id) and use the same noise model and "
        f"disparity/depth gates (disparity > {noise.get('min_disparity')} px, depth <= {noise.get('max_depth')} m). "
        "They differ in outlier handling, because a filter cannot revisit an observation: the EKF rejects an "
        + (f"observation whose 4-dof innovation d² exceeds the χ²(4) {p} quantile"
           + (" or whose residual at the updated estimate does, against the pixel noise," if ekf.get("posterior_gate") else "")
           + (" and ends that landmark's track (the id's later sightings are ignored), " if ekf.get("end_failed_tracks") else ", ")
           if p is not None else "no observation by its innovation, ")
        + "while iSAM2 "
        + (f"downweights with a {kernel} kernel (k = {k} on the whitened residual) " if k is not None else "uses no robust kernel ")
        + (f"and rejects an observation of a known landmark only if its predicted reprojection fails the χ²(4) {gate} "
           f"test and is off by more than {floor} px." if gate is not None else "and rejects nothing by reprojection.")
        + " The d² and map comparison below therefore also reflect these differences on data with outliers."
        + (" With --calibrate each dataset's iSAM2 kernel is the one its calibration chose (table above)."
           if calibrated else "")
    )


def preamble(summary: dict) -> str:
    linearisation = summary.get("config", {}).get("ekf", {}).get("linearisation", "standard")
    noise = ("each dataset's noise fitted from its own data, in its noise.toml" if summary.get("calibrated")
             else "resolved values in config.toml")
    made = summary.get("provenance", {})
    command = f": {made['command']}" if made.get("command") else ""
    return (f"Measured with {provenance.stamp(made)}{command}. Configuration preset '{summary.get('preset', 'default')}', "
            f"EKF linearisation '{linearisation}' ({noise}), {summary['machine']['cpus']} CPUs.")


def markdown(summary: dict, figures: dict[str, list[tuple[str, str]]]) -> str:
    lines = ["# vislam bench report", "", preamble(summary), ""]
    for title, header, rows in tables(summary):
        lines += [f"## {title}", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        lines += ["| " + " | ".join(r) + " |" for r in rows]
        lines.append("")
    lines += ["## Notes", ""] + [f"- {n}" for n in notes(summary)] + [""]
    for name, figs in figures.items():
        lines += [f"## {name}", ""]
        for fname, caption in figs:
            lines += [f"![{caption}]({fname})", "", f"*{caption}*", ""]
    return "\n".join(lines)


def _html(summary: dict, figures: dict[str, list[tuple[str, str]]], folder: Path) -> str:
    esc = html.escape
    parts = ["<!doctype html><html><head><meta charset='utf-8'><title>vislam bench report</title><style>",
             "body{font-family:system-ui,sans-serif;max-width:1100px;margin:2em auto;color:#222}",
             "table{border-collapse:collapse;margin:1em 0;font-size:13px}td,th{border:1px solid #ccc;padding:3px 7px;text-align:right}",
             "th{background:#f3f3f3}td:first-child,td:nth-child(2){text-align:left}img{max-width:100%}figure{margin:1.5em 0}",
             "figcaption{font-size:13px;color:#555}</style></head><body><h1>vislam bench report</h1>",
             f"<p>{esc(preamble(summary))}</p>"]
    for title, header, rows in tables(summary):
        parts.append(f"<h2>{esc(title)}</h2><table><tr>" + "".join(f"<th>{esc(h)}</th>" for h in header) + "</tr>")
        parts += ["<tr>" + "".join(f"<td>{esc(c)}</td>" for c in r) + "</tr>" for r in rows]
        parts.append("</table>")
    parts.append("<h2>Notes</h2><ul>" + "".join(f"<li>{esc(n)}</li>" for n in notes(summary)) + "</ul>")
    for name, figs in figures.items():
        parts.append(f"<h2>{esc(name)}</h2>")
        for fname, caption in figs:
            data = base64.b64encode((folder / fname).read_bytes()).decode()
            parts.append(f"<figure><img alt='{esc(caption)}' src='data:image/png;base64,{data}'>"
                         f"<figcaption>{esc(caption)}</figcaption></figure>")
    parts.append("</body></html>")
    return "\n".join(parts)


def write(folder: Path, summary: dict, figures: dict[str, list[tuple[str, str]]]) -> None:
    (folder / "report.md").write_text(markdown(summary, figures))
    (folder / "report.html").write_text(_html(summary, figures, folder))


def scoreboard(summary: dict) -> tuple[str, list[str], list[list[str]]]:
    """One row per dataset: the ARMSE and the 4-DoF ATE of every backend of the bench, against the truth."""
    labels = list(dict.fromkeys(b for d in summary["datasets"].values() for b in d["backends"]))
    header = ["dataset", "truth"] + [f"{b} ARMSE / ATE [m]" for b in labels]
    rows = []
    for name, d in summary["datasets"].items():
        cells = [f"{_f(m.get('armse_m'))} / {_f(m.get('ate_m'))}" if (m := d["backends"].get(b)) else "—" for b in labels]
        rows.append([name, "yes" if d["ground_truth"] else "none"] + cells)
    return "Scoreboard: ARMSE (unaligned, Clement et al. 2015) / ATE (4-DoF) against the truth", header, rows


def _aligned(header: list[str], rows: list[list[str]]) -> list[str]:
    """The header and the rows as lines of left-aligned columns, two spaces apart."""
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
    fmt = "  ".join(f"{{:{w}}}" for w in widths)
    return [fmt.format(*header)] + [fmt.format(*r) for r in rows]


def console_table(summary: dict) -> str:
    _, header, rows = next(t for t in tables(summary) if t[0] == "Backends")
    keep = [header.index(h) for h in ("dataset", "backend", "ATE 4-DoF [m]", "runtime [s]", "median [ms]", "peak RSS [MB]")]
    return "\n".join(_aligned([header[i] for i in keep], [[r[i] for i in keep] for r in rows]))


def scoreboard_text(summary: dict) -> str:
    """The scoreboard as aligned text: its title, then a row per dataset."""
    title, header, rows = scoreboard(summary)
    return "\n".join([title] + _aligned(header, rows))
