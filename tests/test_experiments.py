"""Experiment files: every file in experiments/ loads and resolves; schema errors; statistics; notes."""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from hecrl_agents.config import build_config, flatten_keys, to_dict
from hecrl_agents.experiments import ExperimentError, load_experiment, plan_runs
from hecrl_agents.experiments.index import read_notes, write_index
from hecrl_agents.experiments.paper import PaperResults
from hecrl_agents.experiments.resolve import fingerprint, is_current, recipe_dir
from hecrl_agents.experiments.stats import Aggregate, stratified_bootstrap, updates_to_threshold
from hecrl_agents.experiments.summary import group_results

ROOT = Path(__file__).resolve().parents[1]
EXPERIMENTS = sorted((ROOT / "experiments").rglob("*.toml"))

TINY = """
title = "tiny"
env = "HECRL/PPP-Cube-1-v0"
modality = "state"
seeds = [0, 1]
updates = 20

[datasets.d]
episodes = 3
episode_length = 50

[evaluation]
every = 10
episodes = 1

[methods.gciql]
preset = "smoke/gciql"
"""


def write(tmp_path, text, name="exp.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_there_are_experiment_files():
    names = {p.relative_to(ROOT / "experiments").as_posix() for p in EXPERIMENTS}
    assert "quickstart.toml" in names
    assert {"cpu/ppp-cube-1-state.toml", "cpu/factoredness-ppp-cube-3-state.toml"} <= names
    assert len([n for n in names if n.startswith("paper/")]) == 5


@pytest.mark.parametrize("path", EXPERIMENTS, ids=lambda p: p.relative_to(ROOT / "experiments").as_posix())
def test_every_experiment_file_resolves_to_configs_the_cli_accepts(path):
    experiment = load_experiment(path)
    runs = plan_runs(experiment, runs_dir="RUNS", datasets_dir="DATA")
    assert runs and len(runs) == len(experiment.seeds) * len({r.method for r in runs})
    for run in runs:
        assert run.config.dataset.startswith("DATA/") and Path(run.config.out) == run.run_dir
        assert run.config.eval_every == experiment.evaluation.every
        # what hecrl-train would build from the same keys: the same config
        flat = flatten_keys(dataclasses.asdict(run.config))
        assert build_config(base=flat) == run.config


def test_paper_experiments_cover_every_row_of_the_paper():
    paper = PaperResults.read(ROOT / "experiments" / "paper" / "results.csv")
    covered = set()
    for path in (ROOT / "experiments" / "paper").glob("*.toml"):
        experiment = load_experiment(path)
        for method in experiment.methods.values():
            for table, name in method.paper.items():
                if table == "generalisation":
                    covered |= {(table, t.paper_row, name) for t in experiment.evaluation.targets}
                else:
                    covered.add((table, experiment.paper.row, name))
    assert set(paper.numbers) - covered == set()


def test_paper_csv_is_the_papers():
    shared = ROOT.parent / "shared" / "paper" / "results.csv"
    if not shared.is_file():
        pytest.skip("../shared is not beside this checkout")
    assert (ROOT / "experiments" / "paper" / "results.csv").read_text() == shared.read_text()


P = 'preset = "smoke/gciql"'
SCHEMA_ERRORS = [
    (("updates = 20", "updates = 20\nupdate = 3"), r"unknown key 'update'; did you mean 'updates'"),
    ((P, 'preset = "smoke/gciq"'), r"\[methods.gciql\]: unknown preset 'smoke/gciq'"),
    ((P, P + '\noverrides = { "iql.alpah" = 1 }'), r"did you mean 'iql.alpha'"),
    (("episodes = 3", 'episodes = "many"'), r"datasets.d\].episodes = 'many': expected int"),
    (("every = 10", "every = 0"), r"every and episodes must be >= 1"),
    (('modality = "state"', 'modality = "sound"'), r"modality = 'sound'"),
    (('env = "HECRL/PPP-Cube-1-v0"', 'env = "HECRL/PPP-Kube-1-v0"'), r"\[datasets.d\]: env:"),
    ((P, P + '\nextras = ["factoredness"]'), r"factoredness_pairs is 0"),
    ((P, P + '\ndataset = "e"'), r"dataset = 'e': recipes are d"),
    (
        ("[methods.gciql]", '[methods.x]\nfrom = "gciql"\nvariant = "ec-iql"\n[methods.gciql]'),
        r"need an EC-SGIQL",
    ),
    (("seeds = [0, 1]", "seeds = [0, 0]"), r"seeds = \[0, 0\]: expected distinct"),
    ((P, P + '\nfigures = ["Diag nosis"]'), r"figures \['Diag nosis'\]: names of lowercase"),
]


@pytest.mark.parametrize(("change", "message"), SCHEMA_ERRORS)
def test_schema_errors_name_the_file_table_and_fix(tmp_path, change, message):
    path = write(tmp_path, TINY.replace(*change))
    with pytest.raises(ExperimentError, match=message) as error:
        load_experiment(path)
    assert str(path) in str(error.value)


def test_image_methods_need_an_encoded_recipe_of_the_right_kind(tmp_path):
    pixels = TINY.replace('modality = "state"', 'modality = "image"').replace(
        "[evaluation]", '[datasets.dlp]\nsource = "d"\nencoder = { preset = "smoke/dlp" }\n\n[evaluation]'
    )
    with pytest.raises(ExperimentError, match=r"holds pixels: train on an encoded recipe"):
        load_experiment(
            write(tmp_path, pixels.replace('preset = "smoke/gciql"', 'preset = "smoke/gciql"\ndataset = "d"'))
        )
    with pytest.raises(ExperimentError, match=r"agent gciql trains on vqvae latents; recipe 'dlp' makes dlp"):
        load_experiment(
            write(
                tmp_path, pixels.replace('preset = "smoke/gciql"', 'preset = "smoke/gciql"\ndataset = "dlp"')
            )
        )
    bad_key = pixels.replace(
        'encoder = { preset = "smoke/dlp" }', 'encoder = { preset = "smoke/dlp", stepz = 3 }'
    )
    with pytest.raises(ExperimentError, match=r"datasets.dlp.encoder\]: unknown config key 'stepz'"):
        load_experiment(write(tmp_path, bad_key))


def test_recipes_are_shared_by_content_and_fingerprints_follow_settings(tmp_path):
    one = load_experiment(write(tmp_path, TINY, "one.toml"))
    two = load_experiment(write(tmp_path, TINY.replace('title = "tiny"', 'title = "other"'), "two.toml"))
    three = load_experiment(write(tmp_path, TINY.replace("episodes = 3", "episodes = 4"), "three.toml"))
    assert recipe_dir(one, "d", "D") == recipe_dir(two, "d", "D") != recipe_dir(three, "d", "D")
    run_one, run_two = (
        plan_runs(one)[0],
        plan_runs(
            load_experiment(write(tmp_path, TINY.replace("updates = 20", "updates = 30"), "four.toml"))
        )[0],
    )
    assert fingerprint(one, run_one) == fingerprint(two, plan_runs(two)[0])
    assert fingerprint(one, run_one) != fingerprint(one, run_two)
    # the matmul precision is the machine's choice, like compiling: results stay valid across machines
    fp32 = plan_runs(one)[0]
    fp32.config.iql.precision = "float32"
    assert fingerprint(one, fp32) == fingerprint(one, run_one)


def test_a_result_written_before_a_setting_existed_stays_current(tmp_path):
    """Adding a setting changes every fingerprint (the config is hashed whole); a finished result from
    before it, with the setting at its default, must not be trained again by the next sweep, and one
    whose own settings or protocol differ must."""
    tiny = load_experiment(write(tmp_path, TINY))
    run = plan_runs(tiny)[0]
    saved = to_dict(run.config)
    del saved["eit"]["critic_head_norm"]  # as written before the field existed
    old = {"done": True, "config": saved, "fingerprint": fingerprint(tiny, run, saved)}
    assert old["fingerprint"] != fingerprint(tiny, run) and is_current(tiny, run, old)
    other = {**saved, "iql": {**saved["iql"], "alpha": 0.2}}
    assert not is_current(tiny, run, {**old, "config": other, "fingerprint": fingerprint(tiny, run, other)})
    moved = load_experiment(write(tmp_path, TINY.replace("every = 10", "every = 5"), "moved.toml"))
    assert not is_current(moved, plan_runs(moved)[0], old)  # written under another protocol
    assert not is_current(tiny, run, {"done": True, "fingerprint": "0" * 12})  # nothing to read back


def test_stratified_bootstrap_resamples_within_tasks():
    # one task: the percentile bootstrap of the mean lies within the data and around the mean
    low, high = stratified_bootstrap([[0.1, 0.5, 0.9]])
    assert 0.1 <= low < 0.5 < high <= 0.9
    # two tasks with no spread inside each: a stratified resample never mixes them, so no interval
    assert stratified_bootstrap([[0.2, 0.2, 0.2], [0.8, 0.8]]) == pytest.approx((0.5, 0.5))
    # it agrees with a direct computation of the same resampling
    rng = np.random.default_rng(0)
    data = np.array([0.0, 0.25, 1.0, 0.5])
    draws = [data[rng.integers(0, 4, 4)].mean() for _ in range(2000)]
    assert stratified_bootstrap([data]) == pytest.approx(tuple(np.percentile(draws, [2.5, 97.5])))
    # rliable 1.2.0 (get_interval_estimates, 20,000 replicates, mean over runs x tasks) gives
    # [0.2833, 0.7167] for these scores (3 runs x 2 tasks), computed once in a scratch environment
    assert stratified_bootstrap([[0.1, 0.5, 0.9], [0.6, 0.7, 0.2]], replicates=20_000) == pytest.approx(
        (0.2833, 0.7167), abs=0.01
    )
    cell = Aggregate.of([0.0, 1.0])
    assert (cell.mean, cell.std, cell.n) == (0.5, 0.5, 2) and cell.text().startswith("0.5 ± 0.5 [")


def test_updates_to_threshold():
    curves = [{1000: 0.0, 2000: 0.4, 3000: 0.8}, {1000: 0.2, 2000: 0.7, 3000: 0.9}]
    result = updates_to_threshold(curves, 0.5)
    assert result.updates == 2000 and result.low == 2000 and result.high == 3000
    assert result.peak == pytest.approx(0.85) and result.peak_updates == 3000
    never = updates_to_threshold([{10: 0.0, 20: 0.1}], 0.5)
    assert never.updates is None and never.text() == "not reached by 20 (peak 10% at 20)"


def test_index_keeps_hand_written_notes(tmp_path):
    result = {
        "experiment": "x", "method": "m", "label": "M", "seed": 0, "env_id": "HECRL/PPP-Cube-1-v0",
        "modality": "state", "metric": "success", "paper_row": None, "paper": {}, "created": "t",
        "final": {"success": 0.5, "step": 10}, "evaluations": [{"step": 10, "success": 0.5}],
        "budget": {"transitions": 10, "updates": 10, "eval_episodes": 1, "eval_every": 10, "wall_seconds": 6},
        "machine": {"nproc": 2, "cpu": "cpu", "torch": "2", "torch_threads": 1},
    }  # fmt: skip
    summaries = group_results([result], experiments_dir=None)
    index = tmp_path / "results.md"
    write_index(summaries, PaperResults.empty(), index, tmp_path / "pages", 0.5)
    text = index.read_text()
    assert "<!-- notes:summary -->" in text and "<!-- notes:x -->" in text and "50.0 ± 0.0" in text
    index.write_text(text.replace("_No notes yet.", "GCIQL learns here.\n_No notes yet.", 1))
    write_index(summaries, PaperResults.empty(), index, tmp_path / "pages", 0.5)
    assert read_notes(index)["summary"].startswith("GCIQL learns here.")
    assert json.dumps(read_notes(index)).count("GCIQL learns here.") == 1


def test_figures_split_the_learning_curves_without_touching_fingerprints(tmp_path):
    """Diagnosis rows get a figure of their own beside the baselines named in it; the headline figure
    keeps the paper's methods; moving a method between figures keeps its results current."""
    from hecrl_agents.experiments import pages
    from hecrl_agents.experiments.summary import MethodSummary

    extra = '\n[methods.wide]\npreset = "smoke/gciql"\noverrides = { "iql.hidden_dim" = 64 }\n'
    plain = load_experiment(write(tmp_path, TINY + extra, "plain.toml"))
    baseline = TINY.replace(P, P + '\nfigures = ["main", "diagnosis"]')
    grouped_text = baseline + extra + 'figures = ["diagnosis"]\n'
    grouped = load_experiment(write(tmp_path, grouped_text, "grouped.toml"))
    assert grouped.methods["wide"].figures == ["diagnosis"] and plain.methods["wide"].figures == ["main"]
    for a, b in zip(plan_runs(plain), plan_runs(grouped), strict=True):
        assert fingerprint(plain, a) == fingerprint(grouped, b)
    curve = [{"seed": 0, "evaluations": [{"step": 10, "success": 0.5}, {"step": 20, "success": 0.7}]}]
    methods = [
        MethodSummary(name, name.upper(), None, {}, curve, figures=tuple(grouped.methods[name].figures))
        for name in ("gciql", "wide")
    ]
    summary = type("Summary", (), {"methods": methods, "metric": "success", "row": "PPP-Cube-1 (state)"})()
    series = {m.label: m.curves("success") for m in methods}
    assert {k: list(v) for k, v in pages.curve_figures(summary, series).items()} == {
        "main": ["GCIQL"],
        "diagnosis": ["GCIQL", "WIDE"],
    }
    baselines_only = {"GCIQL": series["GCIQL"]}  # the diagnosis row has no results yet: no figure for it
    assert list(pages.curve_figures(summary, baselines_only)) == ["main"]
    colors = pages.figure_colors(pages.curve_figures(summary, series))
    assert colors == {"GCIQL": "C0", "WIDE": "C1"}  # GCIQL keeps its colour in the diagnosis figure
    assets = tmp_path / "pages" / "exp"
    text = pages._curve_section(summary, assets, lambda path: path.name, 0.5)
    assert (assets / "curve.png").is_file() and (assets / "curve-diagnosis.png").is_file()
    assert "(curve.png)" in text and "(curve-diagnosis.png)" in text and "| WIDE |" in text


def test_a_curves_mean_goes_on_over_the_seeds_that_went_further():
    from hecrl_agents.experiments.plots import partial_mean

    curves = [{10: 0.0, 20: 0.2}, {10: 0.0, 20: 0.4, 30: 0.6, 40: 0.9}, {10: 0.2, 20: 0.6, 30: 0.8}]
    assert partial_mean(curves, after=20) == {30: pytest.approx(0.7)}  # at 40 only one seed: no mean
    assert partial_mean(curves[:1], after=10) == {}


def test_seeds_stopped_at_different_updates_are_compared_at_their_common_budget():
    from hecrl_agents.experiments.summary import MethodSummary

    def result(seed, successes):
        evaluations = [{"step": 10 * (k + 1), "success": v} for k, v in enumerate(successes)]
        return {"seed": seed, "evaluations": evaluations, "final": evaluations[-1]}

    method = MethodSummary("gciql", "GCIQL", None, {}, [result(0, [0.1, 0.5, 0.9]), result(1, [0.1, 0.3])])
    assert method.common_step() == 20
    assert method.final_values("success") == [0.5, 0.3]  # not 0.9 from a longer run beside 0.3
    assert method.final("success").mean == pytest.approx(40.0)
    same = MethodSummary("gciql", "GCIQL", None, {}, [result(0, [0.1, 0.5]), result(1, [0.2, 0.3])])
    assert same.common_step() is None and same.final_values("success") == [0.5, 0.3]


def test_the_per_seed_table_shows_each_seed_and_marks_the_unfinished_ones(tmp_path):
    """The mean hides a seed that stopped early or one that alone solved tasks: one row per seed."""
    import csv

    from hecrl_agents.experiments import pages
    from hecrl_agents.experiments.summary import MethodSummary

    def result(seed, done, successes):
        evaluations = [{"step": 2500 * (k + 1), "success": v} for k, v in enumerate(successes)]
        return {"seed": seed, "done": done, "evaluations": evaluations}

    seeds = [result(0, True, [0.1, 0.55]), result(2, False, [0.125])]
    gciql = MethodSummary("gciql", "GCIQL", None, {}, seeds)
    hiql = MethodSummary("hiql", "HIQL", None, {}, [{"seed": 0, "evaluations": [{"step": 2500}]}])
    text = pages.seed_table([gciql, hiql], "success", "g", tmp_path / "seeds.csv")
    lines = text.splitlines()
    assert lines[0] == "| method | seed | 2,500 | 5,000 |"
    assert lines[2:] == ["| GCIQL | 0 | 10 | 55 |", "| GCIQL | 2 (unfinished) | 12.5 | - |"]  # no HIQL row
    with (tmp_path / "seeds.csv").open() as handle:
        rows = list(csv.reader(handle))
    assert rows[0] == ["method", "seed", "updates", "success"] and rows[-1] == ["GCIQL", "2", "2500", "12.5"]
    assert pages.seed_table([hiql], "success", "g", tmp_path / "none.csv") == ""


def test_a_finished_runs_video_is_published_beside_the_page_and_survives_without_runs(tmp_path):
    from hecrl_agents.experiments import pages
    from hecrl_agents.experiments.summary import MethodSummary

    def run(seed, done, step):
        run_dir = tmp_path / "runs" / f"seed_{seed}"
        video = run_dir / "eval" / f"step_{step}" / "episode_000.mp4"
        video.parent.mkdir(parents=True)
        video.write_bytes(b"mp4 of seed %d" % seed)
        return {
            "seed": seed,
            "done": done,
            "run_dir": str(run_dir),
            "videos": [str(video.relative_to(run_dir))],
        }

    method = MethodSummary(
        "gciql", "GCIQL", None, {}, [run(0, False, 500), run(1, True, 1000), run(2, True, 1000)]
    )
    summary = type("Summary", (), {"methods": [method]})()
    assets = tmp_path / "pages" / "exp"
    link = lambda path: str(path.relative_to(tmp_path))  # noqa: E731
    text = pages._video_section(summary, assets, link)
    kept = assets / "videos" / "gciql-seed_1-step_1000.mp4"
    assert kept.read_bytes() == b"mp4 of seed 1"  # the first finished seed, copied once
    assert sorted(p.name for p in (assets / "videos").iterdir()) == [kept.name]
    assert "[seed 1, 1,000 updates](pages/exp/videos/gciql-seed_1-step_1000.mp4)" in text
    assert (
        "[seed 0, 500 updates]" in text and "[seed 2, 1,000 updates]" in text
    )  # the rest: this machine only
    import shutil

    shutil.rmtree(tmp_path / "runs")  # a fresh clone: no runs directory, the published copy remains
    method_there = MethodSummary("gciql", "GCIQL", None, {}, method.results)
    text = pages._video_section(type("Summary", (), {"methods": [method_there]})(), assets, link)
    assert "gciql-seed_1-step_1000.mp4" in text and "this machine only" not in text
    big = MethodSummary("hiql", "HIQL", None, {}, [run(3, True, 10)])
    (tmp_path / "runs" / "seed_3" / "eval" / "step_10" / "episode_000.mp4").write_bytes(
        b"0" * (pages.VIDEO_LIMIT + 1)
    )
    assert pages.published_video(big, assets) is None  # too large for the repository: not copied


def test_a_headline_method_with_no_finished_seed_publishes_its_furthest_video_until_one_finishes(tmp_path):
    from hecrl_agents.experiments import pages
    from hecrl_agents.experiments.summary import MethodSummary

    def run(seed, done, step):
        video = tmp_path / "runs" / f"seed_{seed}" / "eval" / f"step_{step}" / "episode_000.mp4"
        video.parent.mkdir(parents=True, exist_ok=True)
        video.write_bytes(b"mp4 %d %d" % (seed, step))
        relative = str(video.relative_to(video.parents[2]))
        return {"seed": seed, "done": done, "run_dir": str(video.parents[2]), "videos": [relative],
                "budget": {"updates": step}}  # fmt: skip

    assets = tmp_path / "pages" / "exp"
    unfinished = [run(0, False, 500), run(1, False, 1500)]
    video = pages.published_video(MethodSummary("hiql", "HIQL", None, {}, unfinished), assets)
    assert video.name == "hiql-seed_1-step_1500-unfinished.mp4" and video.read_bytes() == b"mp4 1 1500"
    diagnosis = MethodSummary("x", "X", None, {}, [run(2, False, 900)], figures=("diagnosis",))
    assert pages.published_video(diagnosis, assets) is None  # diagnosis rows wait for a finished seed
    summary = type("Summary", (), {"methods": [MethodSummary("hiql", "HIQL", None, {}, unfinished)]})()
    text = pages._video_section(summary, assets, lambda path: path.name)
    assert "[seed 1, 1,500 updates, unfinished run](hiql-seed_1-step_1500-unfinished.mp4)" in text
    finished = MethodSummary("hiql", "HIQL", None, {}, [*unfinished, run(2, True, 2000)])
    assert pages.published_video(finished, assets).name == "hiql-seed_2-step_2000.mp4"
    assert sorted(p.name for p in (assets / "videos").iterdir()) == ["hiql-seed_2-step_2000.mp4"]


def test_published_videos_are_not_gitignored_so_a_fresh_clone_has_them():
    import shutil
    import subprocess

    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    published = "docs/results/cpu/ppp-cube-1-state/videos/gciql-seed_0-step_20000.mp4"
    run_video = "runs/cpu/ppp-cube-1-state/gciql/seed_0/eval/step_20000/episode_000.mp4"
    check = ["git", "-C", str(ROOT), "check-ignore", "-q"]
    assert subprocess.run([*check, published]).returncode == 1  # 1: not ignored
    assert subprocess.run([*check, run_video]).returncode == 0  # the runs directory stays out of git
