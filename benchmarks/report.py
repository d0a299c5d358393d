"""What every benchmark records beside its table, and how it appends to docs/benchmarks.md."""

from __future__ import annotations

import datetime
import importlib.metadata
import os
import platform
import shlex
import subprocess
import sys
from pathlib import Path

from hecrl_agents.experiments.results import cpu_model  # one CPU description for benchmarks and results

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "benchmarks.md"
DOC_HEADER = (
    "# Benchmarks\n\n"
    "Results are appended by the scripts in `benchmarks/`; timings are compared as ratios of quantities "
    "measured in the same run.\n"
)


def machine_info(packages: tuple[str, ...] = ()) -> dict[str, str]:
    """Date, machine, Python and package versions, git commit and the exact command of this run."""
    git = subprocess.run(["git", "describe", "--always", "--dirty"], capture_output=True, text=True, cwd=ROOT)
    python = Path(sys.executable)
    if python.is_relative_to(Path.cwd()):
        python = python.relative_to(Path.cwd())
    versions = {}
    for name in packages:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return {
        "date": datetime.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z"),
        "nproc": str(os.cpu_count()),
        "CPU": cpu_model(),
        "python": platform.python_version(),
        **versions,
        "MUJOCO_GL": os.environ.get("MUJOCO_GL", ""),
        "code": f"git {git.stdout.strip() or 'unknown'}",
        "command": f"`{shlex.join([str(python), *sys.argv])}` (in `{Path.cwd()}`)",
    }


def append_section(script: str, info: dict[str, str], body: str, extra_lines: tuple[str, ...] = ()) -> None:
    """Append a section (title, machine facts, ``extra_lines``, then ``body``) to docs/benchmarks.md."""
    facts = [f"- {key}: {value}" for key, value in info.items() if key != "date"]
    facts += [f"- {line}" for line in extra_lines]
    section = f"\n## `{script}`, {info['date']}\n\n" + "\n".join(facts) + "\n\n" + body.rstrip() + "\n"
    DOC.parent.mkdir(parents=True, exist_ok=True)
    if not DOC.exists():
        DOC.write_text(DOC_HEADER)
    with DOC.open("a") as f:
        f.write(section)
    print(f"Appended to {DOC}")
