"""benchmarks/report.py: every run kept in the history, the latest run of each benchmark on the page."""

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("report", ROOT / "benchmarks" / "report.py")
report = importlib.util.module_from_spec(spec)
spec.loader.exec_module(report)


def run(script: str, date: str, value: str) -> str:
    return f"\n## `{script}`, {date}\n\n- nproc: 2\n\n| x |\n|---|\n| {value} |\n"


def test_the_page_shows_the_latest_run_of_each_benchmark(tmp_path):
    doc, history = tmp_path / "benchmarks.md", tmp_path / "benchmarks-history.md"
    runs = run("bench_b.py", "d1", "b-old") + run("bench_a.py", "d2", "a") + run("bench_b.py", "d3", "b-new")
    history.write_text(report.HISTORY_HEADER + runs)
    before = history.read_text()
    assert report.regenerate(doc, history) == ["bench_a.py", "bench_b.py"]
    page = doc.read_text()
    assert (
        "b-new" in page and "b-old" not in page and page.index("bench_a.py`\n") < page.index("bench_b.py`\n")
    )
    assert "Latest run: d3." in page and "[`bench_b.py`](#bench_bpy)" in page
    assert history.read_text() == before  # the history is the record; the page is derived
    report.append_section("bench_a.py", {"date": "d4", "nproc": "2"}, "| a-new |", ("note",), doc, history)
    assert history.read_text().endswith("## `bench_a.py`, d4\n\n- nproc: 2\n- note\n\n| a-new |\n")
    assert "a-new" in doc.read_text() and "| a |" not in doc.read_text()
    assert report.regenerate(doc, history) == ["bench_a.py", "bench_b.py"]
    assert history.read_text().count("\n## ") == 4


def test_a_run_appended_to_the_page_the_old_way_moves_into_the_history(tmp_path):
    doc, history = tmp_path / "benchmarks.md", tmp_path / "benchmarks-history.md"
    history.write_text(report.HISTORY_HEADER + run("bench_a.py", "d1", "a"))
    report.regenerate(doc, history)
    doc.write_text(doc.read_text() + run("bench_c.py", "d2", "c"))  # e.g. a branch merged later
    assert report.regenerate(doc, history) == ["bench_a.py", "bench_c.py"]
    assert "## `bench_c.py`, d2" in history.read_text() and "| c |" in doc.read_text()
    report.regenerate(doc, history)
    assert history.read_text().count("## `bench_c.py`") == 1


def test_the_committed_page_is_the_regenerated_history(tmp_path):
    (tmp_path / "history.md").write_text((ROOT / "docs" / "benchmarks-history.md").read_text())
    report.regenerate(tmp_path / "page.md", tmp_path / "history.md")
    assert (tmp_path / "page.md").read_text() == (ROOT / "docs" / "benchmarks.md").read_text(), (
        "docs/benchmarks.md is out of date: run `uv run python benchmarks/report.py`"
    )
