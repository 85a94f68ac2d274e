"""What produced a result: vislam's version, the git commit of its source tree, and the command line.

Every bench's ``metrics.json`` carries these under ``"provenance"``, so that a figure copied from it
names the version it was measured at and the command that reproduces it.
"""

from __future__ import annotations

import importlib.metadata
import shlex
import subprocess
from pathlib import Path

_SOURCE = Path(__file__).resolve().parent.parent  # the repository root in a checkout (the package "vislam")


def _git(*args: str) -> str | None:
    try:
        done = subprocess.run(["git", "-C", str(_SOURCE), *args], capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout.strip() if done.returncode == 0 else None


def commit() -> str | None:
    """The short commit of the source tree, ``+dirty`` when the code it runs (the tracked Python files
    outside tests/ and bench/scripts/, pyproject.toml) differs from it; None outside a git checkout (an
    installed wheel). Documents, tests and scripts do not count: they change no figure of a run."""
    sha = _git("rev-parse", "--short=7", "HEAD")
    if sha is None:
        return None
    changes = _git("status", "--porcelain", "--untracked-files=no", "--", "*.py", "pyproject.toml",
                   ":(exclude)tests", ":(exclude)bench/scripts")
    return sha + ("+dirty" if changes else "")


def version() -> str:
    try:
        return importlib.metadata.version("vislam")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def describe(argv: list[str] | None = None) -> dict:
    """``{"version", "commit", "command"}``; ``command`` is ``vislam`` followed by ``argv`` (None: not from the CLI)."""
    return {"version": version(), "commit": commit(),
            "command": None if argv is None else shlex.join(["vislam", *argv])}


def stamp(provenance: dict) -> str:
    """One line for a table's caption: ``vislam 0.1.0 (abc1234)``."""
    return f"vislam {provenance.get('version', 'unknown')}" + (f" ({provenance['commit']})" if provenance.get("commit") else "")
