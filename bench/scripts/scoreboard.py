"""Write the real-data scoreboard of ``docs/experiments.md`` from bench runs.

Each RESULTS folder is the ``--out`` of a ``vislam bench`` run; its ``metrics.json`` gives a table (a row per
dataset: ARMSE and 4-DoF ATE of every backend, beside the paper's published ARMSE where it has the drive)
captioned with the version and the command that measured it. The table replaces what lies between
``<!-- scoreboard:LABEL -->`` and ``<!-- /scoreboard:LABEL -->`` in the document. A folder is given as
``LABEL=FOLDER``, or alone: its label is then ``calibrated`` for a ``vislam bench --calibrate`` run and
``default`` otherwise. Regenerate after every change:

    vislam bench ../shared/data/utias/*.mat ../shared/data/0020.npz ../shared/data/0027.npz --jobs 2 --out results/scoreboard-default
    vislam bench ../shared/data/utias/*.mat ../shared/data/0020.npz ../shared/data/0027.npz --calibrate --jobs 2 --out results/scoreboard-calibrated
    python bench/scripts/scoreboard.py results/scoreboard-default results/scoreboard-calibrated
    make bench && python bench/scripts/scoreboard.py builtin=results/bench
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

from vislam.bench import provenance
from vislam.core.datasets import utias

BACKENDS = {"deadreckon": "dead reckoning", "ekf": "EKF", "ekf_invariant": "invariant EKF", "isam2": "iSAM2"}
DOC = Path(__file__).resolve().parents[2] / "docs" / "experiments.md"


def _f(value) -> str:
    return "—" if value is None else f"{value:.3f}" if value < 10 else f"{value:.2f}"


def label(summary: dict) -> str:
    return "calibrated" if summary.get("calibrated") else "default"


def table(summary: dict) -> str:
    """The Markdown table of one bench's ``metrics.json`` summary, with its caption."""
    made = summary.get("provenance", {})
    published = any(name in utias.PUBLISHED_ARMSE for name in summary["datasets"])
    noise = ("each drive's noise fitted from its own data (`--calibrate`)" if summary.get("calibrated")
             else f"the '{summary.get('preset', 'default')}' configuration")
    lines = [f"Measured with {provenance.stamp(made)}, {noise}, on {summary['machine']['cpus']} CPUs:",
             "", f"    {made.get('command') or '(command not recorded)'}", "",
             "ARMSE (m, unaligned, over every frame with truth) / ATE (m, 4-DoF)."
             + (" The paper's figures are over all but the last 10 frames." if published else ""), ""]
    backends = [b for b in BACKENDS if any(b in d["backends"] for d in summary["datasets"].values())]
    header = ["dataset", "frames"] + ["paper IMU only", "paper SWF"] * published + [BACKENDS[b] for b in backends]
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for name, d in summary["datasets"].items():
        paper = utias.PUBLISHED_ARMSE.get(name, {})
        cells = [name, str(d["frames"])] + [_f(paper.get("imu_only")), _f(paper.get("swf"))] * published
        for b in backends:
            m = d["backends"].get(b)
            cells.append(f"{_f(m.get('armse_m'))} / {_f(m.get('ate_m'))}" if m and m.get("armse_m") is not None else "—")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def replace_block(text: str, name: str, body: str) -> str:
    """``text`` with the block between the ``name`` markers replaced by ``body``; ValueError without them."""
    begin, end = f"<!-- scoreboard:{name} -->", f"<!-- /scoreboard:{name} -->"
    pattern = re.compile(re.escape(begin) + r".*?" + re.escape(end), re.S)
    if not pattern.search(text):
        raise ValueError(f"no '{begin}' ... '{end}' block")
    return pattern.sub(lambda _: f"{begin}\n{body}\n{end}", text, count=1)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("results", nargs="+", help="folders written by vislam bench --out, each FOLDER or LABEL=FOLDER")
    parser.add_argument("--doc", type=Path, default=DOC, help=f"the document to update (default {DOC})")
    args = parser.parse_args(argv)
    try:
        text = args.doc.read_text()
        for given in args.results:
            name, _, folder = given.rpartition("=")
            summary = json.loads((Path(folder) / "metrics.json").read_text())
            text = replace_block(text, name or label(summary), table(summary))
    except (OSError, ValueError, KeyError) as exc:
        print(f"scoreboard: error: {exc}", file=sys.stderr)
        return 2
    args.doc.write_text(text)
    print(f"scoreboard: {len(args.results)} table(s) written into {args.doc}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
