"""How benchmarks are recorded: every run in docs/benchmarks-history.md, the latest of each in
docs/benchmarks.md.

Every bench script records through ``append_section``: the run (title, machine facts, its tables) is
appended to the history, then docs/benchmarks.md is regenerated with one section per benchmark, its
latest run. Regenerating by hand is one command:

    uv run python benchmarks/report.py

A run section found in docs/benchmarks.md but missing from the history (appended there the old way,
e.g. by a branch merged later) is first added to the end of the history, so nothing recorded is lost.
"""

from __future__ import annotations

import datetime
import importlib.metadata
import os
import platform
import re
import shlex
import subprocess
import sys
from pathlib import Path

from hecrl_agents.experiments.results import cpu_model  # one CPU description for benchmarks and results

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "benchmarks.md"
HISTORY = ROOT / "docs" / "benchmarks-history.md"
TITLE = re.compile(r"^## `(?P<script>[^`]+)`, (?P<date>.+)$", flags=re.M)
HISTORY_HEADER = (
    "# Benchmarks: every recorded run\n\n"
    "Oldest first, appended by the scripts in `benchmarks/` (`benchmarks/report.py`); the latest run of "
    "each is in [benchmarks.md](benchmarks.md). Timings are compared as ratios of quantities measured in "
    "the same run.\n"
)


def doc_header(scripts: list[str]) -> str:
    contents = ", ".join(f"[`{s}`](#{_anchor(s)})" for s in scripts)
    return (
        "# Benchmarks\n\n"
        "The latest run of each script in `benchmarks/`, with its machine and command; every earlier run is "
        "in [benchmarks-history.md](benchmarks-history.md). Timings are compared as ratios of quantities "
        "measured in the same run. Each script records its run itself; `uv run python benchmarks/report.py` "
        "regenerates this page from the history.\n\n"
        f"Benchmarks: {contents}.\n"
    )


def _anchor(script: str) -> str:
    """The anchor GitHub gives the title "## `script`"."""
    return re.sub(r"[^a-z0-9_ -]", "", script.lower()).replace(" ", "-")


def native_bfloat16_text() -> str:
    """Whether this CPU computes bfloat16 natively: the same model name covers machines with and without
    it, and bfloat16 timings flip from faster to slower than float32 between them."""
    try:
        from hecrl_agents.precision import native_bfloat16
    except ImportError:
        return "unknown"
    return "yes" if native_bfloat16("cpu") else "no"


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
        "native bfloat16 (AMX or AVX512-BF16)": native_bfloat16_text(),
        "python": platform.python_version(),
        **versions,
        "MUJOCO_GL": os.environ.get("MUJOCO_GL", ""),
        "code": f"git {git.stdout.strip() or 'unknown'}",
        "command": f"`{shlex.join([str(python), *sys.argv])}` (in `{Path.cwd()}`)",
    }


def sections(text: str) -> list[tuple[str, str]]:
    """(script, section text from its title line to the next title) for every run in ``text``."""
    starts = [m.start() for m in TITLE.finditer(text)] + [len(text)]
    return [
        (TITLE.match(text, a)["script"], text[a:b].rstrip() + "\n")
        for a, b in zip(starts, starts[1:], strict=False)
    ]


def regenerate(doc: Path = DOC, history: Path = HISTORY) -> list[str]:
    """Rewrite ``doc`` with the latest run of each benchmark in ``history`` (adding to the history the runs
    that only ``doc`` holds first); returns the scripts, in the order shown."""
    past = sections(history.read_text()) if history.exists() else []
    titles = {text.splitlines()[0] for _, text in past}
    stray = [
        (s, t)
        for s, t in (sections(doc.read_text()) if doc.exists() else [])
        if t.splitlines()[0] not in titles
    ]
    if stray or not history.exists():
        past += stray
        history.write_text(HISTORY_HEADER + "".join("\n" + text for _, text in past))
    latest = {script: text for script, text in past}  # later runs replace earlier ones
    scripts = sorted(latest)
    body = "".join("\n" + _latest_title(latest[s]) for s in scripts)
    doc.write_text(doc_header(scripts) + body)
    return scripts


def _latest_title(section: str) -> str:
    """The section titled by its script alone (one per page, so the contents can link to it), its date in
    the first line; a title without a date also keeps ``sections`` from reading it as a run."""
    title, rest = section.split("\n", 1)
    match = TITLE.match(title)
    return f"## `{match['script']}`\n\nLatest run: {match['date']}.\n\n{rest.lstrip()}"


def append_section(
    script: str,
    info: dict[str, str],
    body: str,
    extra_lines: tuple[str, ...] = (),
    doc: Path = DOC,
    history: Path = HISTORY,
) -> None:
    """Record a run (title, machine facts, ``extra_lines``, then ``body``) in the history and regenerate
    docs/benchmarks.md."""
    facts = [f"- {key}: {value}" for key, value in info.items() if key != "date"]
    facts += [f"- {line}" for line in extra_lines]
    section = f"\n## `{script}`, {info['date']}\n\n" + "\n".join(facts) + "\n\n" + body.rstrip() + "\n"
    history.parent.mkdir(parents=True, exist_ok=True)
    if not history.exists():
        regenerate(doc, history)  # starts the history (from what the page holds)
    with history.open("a") as f:
        f.write(section)
    regenerate(doc, history)
    print(f"Recorded in {history} and {doc}")


if __name__ == "__main__":
    shown = regenerate()
    print(f"wrote {DOC} ({len(shown)} benchmarks, latest runs) from {HISTORY}")
