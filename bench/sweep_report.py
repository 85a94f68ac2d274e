"""A sweep's ``summary.csv``, ``report.md`` and self-contained ``report.html``: the results grouped by
every varied parameter (dataset, backend, each grid key), each metric's mean, median, min and max over
the group's runs (its seeds), and a box plot per metric (the statistics of rpg_trajectory_evaluation's
multi-trial mode)."""

from __future__ import annotations

import base64
import csv
import html
import json
from pathlib import Path

import numpy as np

from vislam.bench import files

METRICS = {  # what a task returns (`sweep.run_task`) -> label, in report order
    "ate_m": "ATE 4-DoF [m]", "ate_se3_m": "ATE SE(3) [m]", "ate_smoothed_m": "ATE smoothed, 4-DoF [m]",
    "rpe_m": "RPE [m]", "nees_mean": "pose NEES against the truth (6 expected)",
    "nis_per_dof": "NIS per degree of freedom (1 expected)",
    "passed": "EKF-vs-iSAM2 consistency: checks passed (1 = all)", "d2_median": "EKF vs iSAM2: pose d² median",
    "d2_p95": "EKF vs iSAM2: pose d² 95th percentile", "landmark_fraction": "EKF vs iSAM2: landmarks with d² ≤ 9",
    "covariance_ratio": "EKF vs iSAM2: covariance ratio (smallest generalised eigenvalue)",
    "runtime_s": "runtime [s]", "frame_ms_median": "median time per frame [ms]",
    "time_growth": "time per frame, last against first tenth", "rss_mb_max": "largest RSS during the run [MB]",
    "frame_failures": "frames that failed",
}
STATS = ("mean", "median", "min", "max")


def _value(line: dict, key: str):
    """The line's value of a grouping key; "—" for a grid key its backend does not read."""
    return line[key] if key in ("dataset", "backend") else line["params"].get(key, "—")


def _text(value) -> str:
    return value if isinstance(value, str) else json.dumps(value)


def grouped(lines: list[dict], by: list[str]) -> dict[tuple, list[dict]]:
    """Lines by their values of ``by``, groups in order of first appearance."""
    out: dict[tuple, list[dict]] = {}
    for line in lines:
        out.setdefault(tuple(_text(_value(line, k)) for k in by), []).append(line)
    return out


def values(group: list[dict], metric: str) -> np.ndarray:
    return np.array([line["metrics"][metric] for line in group
                     if line["status"] == "ok" and line["metrics"].get(metric) is not None], dtype=float)


def statistics(v: np.ndarray) -> dict[str, float | None]:
    if not v.size:
        return dict.fromkeys(STATS)
    return {"mean": float(v.mean()), "median": float(np.median(v)), "min": float(v.min()), "max": float(v.max())}


def present(lines: list[dict]) -> list[str]:
    seen = {k for line in lines if line["status"] == "ok" for k, v in line["metrics"].items() if v is not None}
    return [m for m in METRICS if m in seen]


def write_csv(path: Path, lines: list[dict], by: list[str]) -> None:
    metrics = present(lines)
    with files.staged_file(path) as tmp, open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow([*by, "runs", "failed", *(f"{m}_{s}" for m in metrics for s in STATS)])
        for key, group in grouped(lines, by).items():
            ok = sum(line["status"] == "ok" for line in group)
            stats = [statistics(values(group, m))[s] for m in metrics for s in STATS]
            w.writerow([*key, ok, len(group) - ok, *("" if v is None else repr(v) for v in stats)])


def _label(key: tuple, by: list[str]) -> str:
    return " · ".join(v if k in ("dataset", "backend") else f"{k}={v}" for k, v in zip(by, key) if v != "—")


def box_plot(path: Path, metric: str, groups: dict[tuple, list[dict]], by: list[str]) -> None:
    """One box per group, a panel per dataset (each on its own scale: a drive of 1 km and one of 80 m
    do not share an axis)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [k for k, g in groups.items() if values(g, metric).size]
    panels: dict[str, list[tuple]] = {}
    for k in keys:  # k[0] is the dataset (`sweep.varied`)
        panels.setdefault(k[0], []).append(k)
    fig, axes = plt.subplots(len(panels), 1, squeeze=False, figsize=(8, 0.6 + 0.38 * len(keys) + 0.5 * len(panels)),
                             height_ratios=[len(v) for v in panels.values()])
    for ax, (dataset, rows) in zip(axes[:, 0], panels.items()):
        ax.boxplot([values(groups[k], metric) for k in rows], orientation="horizontal", widths=0.6)
        for i, k in enumerate(rows, start=1):  # every run, over its box
            v = values(groups[k], metric)
            ax.plot(v, np.full(v.size, i), ".", color="tab:blue", alpha=0.6, ms=4)
        ax.set_yticks(range(1, len(rows) + 1), [_label(k[1:], by[1:]) for k in rows], fontsize=7)
        ax.invert_yaxis()
        ax.set_title(dataset, fontsize=8, loc="left")
        ax.grid(axis="x", alpha=0.3)
    axes[-1, 0].set_xlabel(METRICS[metric])
    fig.tight_layout()
    with files.staged_file(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)


def _write_text(path: Path, text: str) -> None:
    with files.staged_file(path) as tmp:
        tmp.write_text(text)


def _f(v) -> str:
    return "—" if v is None else f"{v:.4g}"


def write(out: Path, spec, lines: list[dict]) -> None:
    """``summary.csv``, a box plot per metric, ``report.md`` and ``report.html`` into ``out``."""
    from vislam.bench.sweep import varied

    by = varied(spec)
    write_csv(out / "summary.csv", lines, by)
    metrics = present(lines)
    for old in out.glob("box_*.png"):  # of metrics an earlier SPEC had
        if old.stem.removeprefix("box_") not in metrics:
            old.unlink()
    groups = grouped(lines, by)
    failed = [line for line in lines if line["status"] != "ok"]
    intro = (f"{len(lines)} tasks ({len(failed)} failed): datasets {', '.join(spec.datasets)}; backends "
             f"{', '.join(spec.backends)}; seeds {', '.join(map(str, spec.seeds))} (generated datasets only)"
             + "".join(f"; {k} in {', '.join(map(_text, v))}" for k, v in spec.grid.items())
             + f". Grouped by {', '.join(by)}; statistics over each group's runs. Every run: summary.csv, results.jsonl.")
    md, body = ["# vislam sweep", "", intro, ""], [f"<p>{html.escape(intro)}</p>"]
    for metric in metrics:
        figure = f"box_{metric}.png"
        box_plot(out / figure, metric, groups, by)
        runs = {k: values(g, metric) for k, g in groups.items()}
        rows = [(_label(k, by), v.size, statistics(v)) for k, v in runs.items() if v.size]
        md += [f"## {METRICS[metric]}", "", "| group | runs | mean | median | min | max |", "|---|---|---|---|---|---|"]
        md += [f"| {name} | {n} | " + " | ".join(_f(s[k]) for k in STATS) + " |" for name, n, s in rows]
        md += ["", f"![{METRICS[metric]}]({figure})", ""]
        data = base64.b64encode((out / figure).read_bytes()).decode()
        body.append(f"<h2>{html.escape(METRICS[metric])}</h2><table><tr><th>group</th><th>runs</th>"
                    + "".join(f"<th>{s}</th>" for s in STATS) + "</tr>"
                    + "".join(f"<tr><td>{html.escape(name)}</td><td>{n}</td>" + "".join(f"<td>{_f(s[k])}</td>" for k in STATS)
                              + "</tr>" for name, n, s in rows)
                    + f"</table><img alt='{html.escape(METRICS[metric])}' src='data:image/png;base64,{data}'>")
    if failed:
        why = [f"{line['dataset']} {line['backend']} seed {line['seed']} {_text(line['params'])}: {line['error']}"
               for line in failed]
        md += ["## Failed tasks", ""] + [f"- {w}" for w in why] + [""]
        body.append("<h2>Failed tasks</h2><ul>" + "".join(f"<li>{html.escape(w)}</li>" for w in why) + "</ul>")
    _write_text(out / "report.md", "\n".join(md))
    _write_text(out / "report.html",
        "<!doctype html><html><head><meta charset='utf-8'><title>vislam sweep</title><style>"
        "body{font-family:system-ui,sans-serif;max-width:1000px;margin:2em auto;color:#222}"
        "table{border-collapse:collapse;margin:1em 0;font-size:13px}td,th{border:1px solid #ccc;padding:3px 7px;"
        "text-align:right}td:first-child{text-align:left}img{max-width:100%}</style></head><body><h1>vislam sweep</h1>"
        + "".join(body) + "</body></html>")
