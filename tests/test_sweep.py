"""hecrl-sweep and hecrl-report end to end on a tiny experiment: local processes, submitit, Ray."""

import csv
import dataclasses
import importlib.util
import json
import threading
import time

import numpy as np
import pytest

from hecrl_agents.experiments import ExperimentError, load_experiment
from hecrl_agents.experiments import datasets as datasets_module
from hecrl_agents.experiments.datasets import ensure_dataset
from hecrl_agents.experiments.jobs import JobSpec, run_job
from hecrl_agents.experiments.report import ReportConfig, write_report
from hecrl_agents.experiments.stats import stratified_bootstrap
from hecrl_agents.experiments.sweep import SweepConfig, run_sweep

SMALL = '{ "iql.hidden_dim" = 32, "iql.num_layers" = 2, batch_size = 32, log_every = 5 }'
TINY = f"""
title = "Tiny sweep"
env = "HECRL/PPP-Cube-1-v0"
modality = "state"
seeds = [0, 1]
updates = UPDATES

[datasets.tiny]
episodes = 3
episode_length = 50
val_fraction = 0.0

[evaluation]
every = 10
episodes = 1
max_steps = 5
videos = 1

[methods.gciql]
label = "GCIQL"
preset = "smoke/gciql"
overrides = {SMALL}
"""
EC_SMALL = (
    '{ batch_size = 32, log_every = 5, subgoal_steps = 5, "eit.embed_dim" = 32, "eit.heads" = 4, '
    '"eit.hidden_dim" = 64, "sgiql.diffuser.layers" = 2, "sgiql.diffuser.embed_dim" = 32, '
    '"sgiql.diffuser.heads" = 4, "sgiql.diffuser.hidden_dim" = 64, "sgiql.num_samples" = 4, '
    '"sgiql.subgoal_interval" = 2 }'
)


@pytest.fixture(scope="module")
def shared_data(tmp_path_factory):
    """One datasets folder for every sweep of this module (recipes are shared by content), its tiny
    recipe collected here, in this process, so the sweeps start no data job."""
    folder = tmp_path_factory.mktemp("sweep-data")
    ensure_dataset(load_experiment(tiny(tmp_path_factory.mktemp("recipe"))), "tiny", folder)
    return folder


def tiny(tmp_path, updates=20, extra=""):
    path = tmp_path / "tiny.toml"
    path.write_text(TINY.replace("UPDATES", str(updates)) + extra)
    return path


def sweep(path, tmp_path, data, **flags):
    config = SweepConfig(
        experiment=str(path),
        runs_dir=str(tmp_path / "runs"),
        datasets_dir=str(data),
        results_dir=str(tmp_path / "results"),
        pages_dir=str(tmp_path / "pages"),
        threads=1,
        **flags,
    )
    return run_sweep(config)


def read_csv(path):
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


def check_results(tmp_path, seeds=(0, 1), updates=20):
    results = {}
    for seed in seeds:
        result = json.loads((tmp_path / "results/tiny/gciql" / f"seed_{seed}.json").read_text())
        assert result["done"] and result["seed"] == seed and result["machine"]["torch_threads"] == 1
        assert [e["step"] for e in result["evaluations"]] == list(range(10, updates + 1, 10))
        budget = result["budget"]
        assert (budget["transitions"], budget["updates"], budget["eval_episodes"]) == (150, updates, 1)
        assert budget["wall_seconds"] > 0 and result["machine"]["cpu"] and result["machine"]["torch"]
        curve = read_csv(tmp_path / "results/tiny/gciql" / f"seed_{seed}.csv")
        assert [int(r["step"]) for r in curve] == [e["step"] for e in result["evaluations"]]
        results[seed] = result
    return results


def test_local_sweep_end_to_end_skips_finished_runs_and_reports(tmp_path, shared_data):
    outcome = sweep(tiny(tmp_path), tmp_path, shared_data, jobs=2, report=True)
    assert not outcome.failed, [o.error for o in outcome.failed]
    assert [o.job for o in outcome.outcomes] == ["gciql-seed_0", "gciql-seed_1"]  # the data existed
    results = check_results(tmp_path)

    # the aggregated table matches the per-seed files
    final = {r["metric"]: r for r in read_csv(tmp_path / "pages/tiny/final.csv")}
    for metric in ("success", "success_fraction"):
        values = [100 * results[s]["final"][metric] for s in (0, 1)]
        row = final[metric]
        assert float(row["mean"]) == pytest.approx(np.mean(values), abs=1e-4)
        assert float(row["std"]) == pytest.approx(np.std(values), abs=1e-4)
        low, high = stratified_bootstrap([values])
        assert (float(row["ci_low"]), float(row["ci_high"])) == pytest.approx((low, high), abs=1e-4)
        assert (int(row["seeds"]), int(row["updates"]), int(row["transitions"])) == (2, 20, 150)
    curve = read_csv(tmp_path / "pages/tiny/curve.csv")
    assert [int(r["updates"]) for r in curve] == [10, 20]
    for row, step in zip(curve, (10, 20), strict=True):
        values = [100 * e["success"] for s in (0, 1) for e in results[s]["evaluations"] if e["step"] == step]
        assert float(row["mean"]) == pytest.approx(np.mean(values), abs=1e-4)
    data = (tmp_path / "pages/tiny/curve.png").read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    page = (tmp_path / "pages/tiny.md").read_text()
    assert "| ours: success (%) |" in page and "![success (%) against updates](tiny/curve.png)" in page
    assert "episode_000.mp4" in page and "updates to 50%" in page

    # a finished run is never redone; a sweep stopped before its second job finished redoes only that one
    created = results[0]["created"]
    again = sweep(tiny(tmp_path), tmp_path, shared_data)
    assert again.outcomes == [] and sorted(again.skipped) == ["gciql-seed_0", "gciql-seed_1"]
    (tmp_path / "results/tiny/gciql/seed_1.json").unlink()
    restarted = sweep(tiny(tmp_path), tmp_path, shared_data, dry_run=True)  # the plan (jobs ran above)
    assert restarted.planned == ["gciql-seed_0", "gciql-seed_1"] and restarted.skipped == ["gciql-seed_0"]
    assert json.loads((tmp_path / "results/tiny/gciql/seed_0.json").read_text())["created"] == created


def job(tmp_path, path, data, method="gciql", seed=0):
    return JobSpec(
        kind="run", experiment=str(path), threads=1, runs_dir=str(tmp_path / "runs"), datasets_dir=str(data),
        results_dir=str(tmp_path / "results"), method=method, seed=seed,
    )  # fmt: skip


def test_an_interrupted_run_resumes_and_keeps_its_clock(tmp_path, shared_data):
    run_job(job(tmp_path, tiny(tmp_path, updates=10), shared_data))  # stopped after 10 updates
    first = json.loads((tmp_path / "results/tiny/gciql/seed_0.json").read_text())
    run_job(job(tmp_path, tiny(tmp_path, updates=20), shared_data))
    second = check_results(tmp_path, seeds=(0,))[0]
    assert second["evaluations"][0] == first["evaluations"][0]  # not recomputed: resumed from latest.pt
    assert second["evaluations"][1]["wall_seconds"] > first["evaluations"][0]["wall_seconds"]
    assert second["fingerprint"] != first["fingerprint"]
    # more evaluation episodes would make the curve mix two protocols: refused, with the way out
    more_episodes = tiny(tmp_path, updates=30)
    more_episodes.write_text(more_episodes.read_text().replace("episodes = 1\n", "episodes = 2\n"))
    with pytest.raises(ExperimentError, match=r"eval.episodes 1 -> 2\); its curve would mix them"):
        run_job(job(tmp_path, more_episodes, shared_data))


def test_keep_checkpoints_keeps_every_evaluation_and_changes_no_result(tmp_path, shared_data):
    """hecrl-sweep --keep-checkpoints: each evaluation's checkpoint is kept (to evaluate a curve point
    again later), and the result is the one the sweep without the flag treats as finished."""
    spec = dataclasses.replace(job(tmp_path, tiny(tmp_path), shared_data), keep_checkpoints=True)
    assert JobSpec.from_json(spec.to_json()) == spec
    run_job(spec)
    kept = sorted(p.name for p in (tmp_path / "runs/tiny/gciql/seed_0/checkpoints").glob("update_*.pt"))
    assert kept == ["update_10.pt", "update_20.pt"]
    plan = sweep(tiny(tmp_path), tmp_path, shared_data, dry_run=True)
    assert plan.skipped == ["gciql-seed_0"]


def crash_before_saving(monkeypatch, step: int):
    """Make a training run stop (KeyboardInterrupt) instead of saving its checkpoint at ``step``
    (``monkeypatch.undo()`` puts the real ``Trainer.save`` back)."""
    from hecrl_agents.train import Trainer

    save = Trainer.save

    def crash(self, name):
        if self.step == step:
            raise KeyboardInterrupt
        save(self, name)

    monkeypatch.setattr(Trainer, "save", crash)


def test_a_stopped_run_leaves_its_curve_so_far_and_the_report_says_so(tmp_path, shared_data, monkeypatch):
    """A run killed after its second evaluation (before that checkpoint is saved) has a result with
    done: false, its two evaluations and the updates done; the page says it is unfinished; the sweep
    then resumes it from the first checkpoint and finishes it."""
    crash_before_saving(monkeypatch, step=20)
    experiment = tiny(tmp_path, updates=30)
    with pytest.raises(KeyboardInterrupt):
        run_job(job(tmp_path, experiment, shared_data))
    partial = json.loads((tmp_path / "results/tiny/gciql/seed_0.json").read_text())
    assert partial["done"] is False
    assert [e["step"] for e in partial["evaluations"]] == [10, 20]
    assert (partial["budget"]["updates"], partial["budget"]["target_updates"]) == (20, 30)
    assert partial["final"] == partial["evaluations"][-1]
    write_report(ReportConfig(paths=[str(tmp_path / "results")], pages_dir=str(tmp_path / "pages")))
    page = (tmp_path / "pages/tiny.md").read_text()
    assert "**Unfinished**" in page and "GCIQL: seed 0 at 20 of 30 updates" in page
    assert "| 20 (unfinished) |" in page
    assert "## Offline probes" not in page  # the tiny recipe has no validation episodes
    # with probes in the evaluations (datasets with validation episodes), the page tabulates them
    for k, evaluation in enumerate(partial["evaluations"]):
        evaluation.update(probe_value_rank=0.5 + k / 10, probe_q_action_grad=0.0)
    probed = tmp_path / "probed/tiny/gciql"
    probed.mkdir(parents=True)
    (probed / "seed_0.json").write_text(json.dumps(partial))
    write_report(ReportConfig(paths=[str(tmp_path / "probed")], pages_dir=str(tmp_path / "probed-pages")))
    page = (tmp_path / "probed-pages/tiny.md").read_text()
    assert "| GCIQL | 10 | 0.500 | 0.000 |" in page and "| GCIQL | 20 | 0.600 | 0.000 |" in page
    assert (tmp_path / "probed-pages/tiny/probes.png").read_bytes()[:4] == b"\x89PNG"
    monkeypatch.undo()  # the real Trainer.save again
    run_job(job(tmp_path, experiment, shared_data))
    done = json.loads((tmp_path / "results/tiny/gciql/seed_0.json").read_text())
    assert done["done"] is True and [e["step"] for e in done["evaluations"]] == [10, 20, 30]
    assert done["budget"]["updates"] == 30
    write_report(ReportConfig(paths=[str(tmp_path / "results")], pages_dir=str(tmp_path / "pages")))
    assert "In progress" not in (tmp_path / "pages/tiny.md").read_text()


def test_a_partial_result_without_checkpoint_is_kept_unless_rerun(tmp_path, shared_data, monkeypatch, capsys):
    """A fresh clone has the committed results/ but not runs/: the sweep must not restart such a run
    from update 0 and overwrite its longer partial result, unless told to (--rerun)."""
    import shutil

    crash_before_saving(monkeypatch, step=20)
    experiment = tiny(tmp_path, updates=30).read_text().replace("seeds = [0, 1]", "seeds = [0]")
    path = tmp_path / "one-seed.toml"
    path.write_text(experiment)
    with pytest.raises(KeyboardInterrupt):
        run_job(job(tmp_path, path, shared_data))
    monkeypatch.undo()  # the real Trainer.save again
    result = tmp_path / "results/one-seed/gciql/seed_0.json"
    partial = result.read_text()
    assert json.loads(partial)["budget"]["updates"] == 20
    shutil.rmtree(tmp_path / "runs/one-seed/gciql")  # the checkpoints are gone
    outcome = sweep(path, tmp_path, shared_data)
    assert outcome.skipped == ["gciql-seed_0"] and not outcome.outcomes
    assert result.read_text() == partial
    said = capsys.readouterr().out
    assert "1 partial with no checkpoint (kept)" in said and "stop at 20 updates" in said
    assert "--rerun" in said
    outcome = sweep(path, tmp_path, shared_data, rerun=True, dry_run=True)  # redone (a job: tests above)
    assert outcome.planned == ["gciql-seed_0"] and outcome.skipped == []


@pytest.mark.slow  # about a minute; the local launcher's sweep test covers the sweep itself
def test_submitit_local_executor(tmp_path, shared_data):
    pytest.importorskip("submitit", reason="submitit is not installed (pip install 'hecrl-agents[slurm]')")
    from hecrl_agents.experiments.launchers import SlurmConfig

    outcome = sweep(
        tiny(tmp_path), tmp_path, shared_data, launcher="slurm", jobs=2, slurm=SlurmConfig(cluster="local")
    )
    assert not outcome.failed, [o.error for o in outcome.failed]
    check_results(tmp_path)
    assert list((tmp_path / "runs/tiny/jobs/submitit").rglob("*_result.pkl"))


def test_ray_local_cluster(tmp_path, shared_data):
    # not importorskip: the launcher must set its environment before ray is first imported
    if importlib.util.find_spec("ray") is None:
        pytest.skip("ray is not installed (pip install 'hecrl-agents[ray]')")
    outcome = sweep(tiny(tmp_path), tmp_path, shared_data, launcher="ray", jobs=2)
    assert not outcome.failed, [o.error for o in outcome.failed]
    check_results(tmp_path)


def test_variants_factoredness_and_generalisation_in_process(tmp_path, shared_data):
    extra = f"""
[methods.ec-sgiql]
label = "EC-SGIQL"
preset = "smoke/ec-sgiql"
extras = ["factoredness", "generalisation"]
overrides = {EC_SMALL}

[methods.ec-iql]
label = "EC-IQL"
from = "ec-sgiql"
variant = "ec-iql"
extras = ["generalisation"]

[methods.hiql]
label = "HIQL"
preset = "smoke/gciql"
extras = ["factoredness"]
overrides = {SMALL.replace("{ ", '{ agent = "hiql", subgoal_steps = 5, ')}
"""
    path = tiny(tmp_path, updates=10, extra=extra)
    text = path.read_text().replace("videos = 1", "videos = 1\nfactoredness_pairs = 3\n" + (
        'targets = [{ env = "HECRL/PPP-Cube-2-v0", objects = 2, max_steps = 4, num_subgoals = 2 }]'
    ))  # fmt: skip
    path.write_text(text)
    experiment = load_experiment(path)
    spec = job(tmp_path, path, shared_data, method="ec-sgiql")
    written = run_job(spec)["results"]
    assert [p.split("/")[-2] for p in written] == ["ec-sgiql", "ec-iql"]
    sgiql = json.loads((tmp_path / "results/tiny/ec-sgiql/seed_0.json").read_text())
    iql = json.loads((tmp_path / "results/tiny/ec-iql/seed_0.json").read_text())
    assert iql["variant"] == "ec-iql" and len(iql["evaluations"]) == 1 and iql["evaluations"][0]["step"] == 10
    factored = sgiql["factoredness"]
    assert (
        factored["pairs"] == 3 and sum(factored["histogram"]) == 3 and 0 <= factored["modified_entities"] <= 1
    )
    assert [row["objects"] for row in sgiql["generalisation"]] == [2] and sgiql["generalisation"][0][
        "num_subgoals"
    ] == 2
    assert "factoredness" not in iql and iql["generalisation"][0]["env_id"].endswith("PPP-Cube-2-v0")
    # extras are cached: a second job on the finished run recomputes nothing
    cached = (tmp_path / "runs/tiny/ec-sgiql/seed_0/extras/ec-sgiql/factoredness.json").stat().st_mtime
    run_job(spec)
    assert (
        tmp_path / "runs/tiny/ec-sgiql/seed_0/extras/ec-sgiql/factoredness.json"
    ).stat().st_mtime == cached
    written = write_report(ReportConfig(paths=[str(tmp_path / "results")], pages_dir=str(tmp_path / "pages")))
    page = (tmp_path / "pages/tiny.md").read_text()
    assert "## Factoredness" in page and "## Generalisation over object counts" in page
    assert "EC-SGIQL: cubes at their goal (%)" in page and "from the checkpoints at 10 updates" in page
    # the first episode on the untrained count is kept beside the page and linked
    assert (tmp_path / "pages/tiny/videos/generalisation/ec-sgiql-seed_0-objects_2.mp4").is_file()
    assert "EC-SGIQL, seed 0, objects: [2](tiny/videos/generalisation/ec-sgiql-seed_0-objects_2.mp4)" in page
    for figure in ("factoredness.png", "generalisation.png"):
        assert (tmp_path / "pages/tiny" / figure).read_bytes()[:4] == b"\x89PNG"
    assert experiment.methods["ec-iql"].from_method == "ec-sgiql"
    # flat AWR subgoals (HIQL's goal actor) are measured the same way
    run_job(job(tmp_path, path, shared_data, method="hiql"))
    hiql = json.loads((tmp_path / "results/tiny/hiql/seed_0.json").read_text())
    assert hiql["factoredness"]["pairs"] == 3 and sum(hiql["factoredness"]["histogram"]) == 3


def test_two_jobs_wanting_one_recipe_collect_it_once(tmp_path, monkeypatch):
    experiment = load_experiment(tiny(tmp_path))
    calls = []

    def slow_collect(experiment, recipe, root, threads):
        calls.append(threading.get_ident())
        time.sleep(0.5)
        root.mkdir(parents=True, exist_ok=True)
        return {"transitions": {"train": 150}}

    monkeypatch.setattr(datasets_module, "_collect", slow_collect)
    roots = []
    workers = [
        threading.Thread(target=lambda: roots.append(ensure_dataset(experiment, "tiny", tmp_path)))
        for _ in range(2)
    ]
    for worker in workers:
        worker.start()
    for worker in workers:
        worker.join()
    assert len(calls) == 1 and len(set(roots)) == 1 and (roots[0] / "recipe.json").is_file()


def test_cli_errors_and_print_config(tmp_path, capsys):
    from hecrl_agents.cli import report, sweep

    bad = tmp_path / "bad.toml"
    bad.write_text(TINY.replace("UPDATES", "20").replace('preset = "smoke/gciql"', 'preset = "smoke/gciq"'))
    with pytest.raises(SystemExit) as exit_code:
        sweep.main([str(bad)])
    assert exit_code.value.code == 2
    assert "unknown preset 'smoke/gciq'; did you mean 'smoke/gciql'" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_code:
        sweep.main(
            [str(tiny(tmp_path)), "--print-config", "--seeds", "3", "--runs-dir", str(tmp_path / "runs")]
        )
    assert exit_code.value.code == 0
    shown = capsys.readouterr().out
    assert '"seed": 3' in shown and '"eval_every": 10' in shown and not (tmp_path / "runs").exists()
    with pytest.raises(SystemExit) as exit_code:
        report.main([str(tmp_path / "nothing")])
    assert exit_code.value.code == 2 and "not a result JSON" in capsys.readouterr().err


def test_default_jobs_use_every_core_as_one_thread_jobs(tmp_path):
    """No flags: one 1-thread job per core, at most one per run (measured faster than one 2-thread job:
    bench_sweep_throughput.py); flags are kept as given."""
    from hecrl_agents.experiments.sweep import jobs_and_threads

    config = SweepConfig(experiment=str(tiny(tmp_path)))
    assert jobs_and_threads(config, cores=2, runs=6) == (2, 1)
    assert jobs_and_threads(config, cores=2, runs=1) == (1, 2)  # one run keeps every core
    assert jobs_and_threads(config, cores=8, runs=3) == (3, 2)
    assert jobs_and_threads(SweepConfig(experiment="x", jobs=1), cores=2, runs=6) == (1, 2)
    assert jobs_and_threads(SweepConfig(experiment="x", threads=2), cores=2, runs=6) == (1, 2)


def test_the_curve_plot_draws_each_seed_to_its_own_last_evaluation(tmp_path, monkeypatch):
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot

    from hecrl_agents.experiments import plots

    drawn = []  # the x values of every line, read as the figure is closed
    close = pyplot.close
    monkeypatch.setattr(
        pyplot,
        "close",
        lambda fig: drawn.extend(list(line.get_xdata()) for line in fig.axes[0].lines) or close(fig),
    )
    seeds = [{2500: 10.0, 5000: 20.0, 7500: 60.0}, {2500: 10.0, 5000: 30.0}]
    path = plots.curve_plot({"GCIQL": seeds}, tmp_path / "curve.png", "success (%)", "t")
    assert path.stat().st_size > 1000
    assert [2500, 5000, 7500] in drawn and [2500, 5000] in drawn  # the seeds, each to its end
    assert drawn[-1] == [2500, 5000]  # the mean: only where both seeds have a number


def test_a_job_stopped_by_a_signal_is_reported_as_stopped_not_failed(tmp_path, monkeypatch, capsys):
    """SIGTERM of a sweep job (its trainer saved the update) ends the job process with STOPPED_EXIT and
    one line, and the launcher reports it as stopped (resumable), not as a failure with a traceback."""
    import subprocess
    import sys

    from hecrl_agents.experiments import jobs, launchers

    spec = JobSpec("run", "x.toml", 1, "runs", "data", "results", method="gciql", seed=0)
    spec_path = tmp_path / "gciql-seed_0.json"
    spec_path.write_text(spec.to_json())

    def stopped(_spec):
        raise KeyboardInterrupt("SIGTERM")

    monkeypatch.setattr(jobs, "run_job", stopped)
    with pytest.raises(SystemExit) as exit_info:
        jobs.run_job_file(str(spec_path))
    assert exit_info.value.code == jobs.STOPPED_EXIT
    assert "job stopped (SIGTERM)" in capsys.readouterr().out
    assert not spec_path.with_suffix(".outcome.json").exists()

    class ExitingLauncher(launchers.LocalLauncher):
        def _start(self, spec):
            log = tmp_path / f"{spec.name}.log"
            code = f"raise SystemExit({jobs.STOPPED_EXIT})"
            return (
                subprocess.Popen([sys.executable, "-c", code]),
                tmp_path / f"{spec.name}.json",
                log.open("a"),
            )

    [outcome] = ExitingLauncher(1, tmp_path).run([spec])
    assert outcome.stopped and not outcome.ok
    assert "the same sweep resumes it" in outcome.error
    assert "STOPPED" in capsys.readouterr().out


@pytest.mark.parametrize("how", ["signal", "KeyboardInterrupt"])
def test_a_stopped_sweep_kills_a_job_that_ignores_sigterm_after_its_grace(tmp_path, monkeypatch, capsys, how):
    """A stop signal (or a KeyboardInterrupt from elsewhere) gives each running job STOP_GRACE_SECONDS to
    save and exit, then kills it and says so: a job stuck in shutdown never hangs the sweep. The signal
    only sets a flag the launcher's loop reads (raised inside Popen.poll it could leave the Popen's
    waitpid lock held and the wait after it blocked forever)."""
    import contextlib
    import signal
    import subprocess
    import sys

    from hecrl_agents.experiments import launchers

    spec = JobSpec("run", "x.toml", 1, "runs", "data", "results", method="gciql", seed=0)
    code = "import signal as s, time; s.signal(s.SIGTERM, s.SIG_IGN); print(1, flush=True); time.sleep(60)"

    class StubbornLauncher(launchers.LocalLauncher):
        def _start(self, spec):
            process = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
            process.stdout.readline()  # SIGTERM is ignored from here on
            return process, tmp_path / f"{spec.name}.json", (tmp_path / f"{spec.name}.log").open("a")

    handlers = []

    @contextlib.contextmanager
    def captured(handler):  # the launcher's stop-signal handler, called by hand below
        handlers.append(handler)
        yield

    real_sleep, calls = time.sleep, []

    def stopped_once(seconds):  # the stop arrives at the launcher's first pause
        calls.append(seconds)
        if len(calls) == 1:
            if how == "signal":
                handlers[0](signal.SIGTERM, None)
            else:
                raise KeyboardInterrupt
        real_sleep(seconds)

    monkeypatch.setattr(launchers, "handle_stop_signals", captured)
    monkeypatch.setattr(launchers, "STOP_GRACE_SECONDS", 1)
    monkeypatch.setattr(launchers.time, "sleep", stopped_once)
    started = time.monotonic()
    with pytest.raises(KeyboardInterrupt):
        StubbornLauncher(1, tmp_path).run([spec])
    assert time.monotonic() - started < 30
    assert "STOPPED gciql-seed_0 (still running after 1 s, killed" in capsys.readouterr().out


def test_a_curve_variant_is_evaluated_at_every_evaluation_of_its_run(tmp_path, shared_data):
    """`curve = true`: EC-IQL as the paper makes it (EC-SGIQL's checkpoints with the subgoals off), one
    evaluation beside each of the trained run's, on its update axis; the run's own evaluations keep
    their subgoals (the settings are restored), and no final-checkpoint evaluation is added."""
    extra = f"""
[methods.ec-sgiql]
label = "EC-SGIQL"
preset = "smoke/ec-sgiql"
overrides = {EC_SMALL}

[methods.ec-iql]
label = "EC-IQL (EC-SGIQL without subgoals)"
from = "ec-sgiql"
variant = "ec-iql"
curve = true
"""
    path = tiny(tmp_path, updates=20, extra=extra)
    written = run_job(job(tmp_path, path, shared_data, method="ec-sgiql"))["results"]
    assert [p.split("/")[-2] for p in written] == ["ec-sgiql", "ec-iql"]
    sgiql = json.loads((tmp_path / "results/tiny/ec-sgiql/seed_0.json").read_text())
    iql = json.loads((tmp_path / "results/tiny/ec-iql/seed_0.json").read_text())
    assert [e["step"] for e in sgiql["evaluations"]] == [e["step"] for e in iql["evaluations"]] == [10, 20]
    assert iql["done"] and iql["variant"] == "ec-iql" and iql["fingerprint"] == sgiql["fingerprint"]
    assert all("variants" not in e for e in sgiql["evaluations"])
    for evaluation in sgiql["evaluations"]:  # subgoals generated in every evaluation of the run itself
        assert evaluation["num_subgoals"] > 0 and "subgoal_fallback_rate" in evaluation
    for evaluation in iql["evaluations"]:  # none in the variant's
        assert "subgoal_fallback_rate" not in evaluation
    assert not (tmp_path / "runs/tiny/ec-sgiql/seed_0/extras/ec-iql/final.json").exists()
    curve = read_csv(tmp_path / "results/tiny/ec-iql/seed_0.csv")
    assert [int(r["step"]) for r in curve] == [10, 20]


def _process_tree(root: int) -> dict[str, str]:
    """{pid: "state wchan cmdline"} of ``root`` and its descendants (Linux /proc), for a hang's report."""
    from pathlib import Path

    parents, info = {}, {}
    for proc in Path("/proc").iterdir():
        try:
            if proc.name.isdigit():
                stat = (proc / "stat").read_text()
                fields = stat[stat.rindex(")") + 2 :].split()
                parents[proc.name] = fields[1]
                command = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
                info[proc.name] = f"{fields[0]} {(proc / 'wchan').read_text()} {command[:160]}"
        except OSError:
            continue
    tree, frontier = {}, [str(root)]
    while frontier:
        pid = frontier.pop()
        if pid in info:
            tree[pid] = info[pid]
        frontier += [child for child, parent in parents.items() if parent == pid]
    return tree


def test_sigterm_of_the_sweep_stops_its_jobs_with_their_checkpoints(tmp_path, shared_data):
    """`kill PID` of hecrl-sweep (a cluster's time limit) stops it as Ctrl-C does: the running job saves
    its checkpoint and exits, the sweep says it stopped and exits with 130, and no job is left running."""
    import os
    import signal
    import subprocess
    import sys
    from pathlib import Path

    path = tiny(tmp_path, updates=100_000).read_text().replace("seeds = [0, 1]", "seeds = [0]")
    (tmp_path / "long.toml").write_text(path.replace("every = 10", "every = 100_000"))
    hecrl_sweep = Path(sys.executable).with_name("hecrl-sweep")
    command = [str(hecrl_sweep), str(tmp_path / "long.toml"), "--threads", "1", "--runs-dir",
               str(tmp_path / "runs"), "--datasets-dir", str(shared_data), "--results-dir",
               str(tmp_path / "results")]  # fmt: skip
    sweep_process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    log = tmp_path / "runs/long/jobs/gciql-seed_0.log"
    deadline = time.monotonic() + 240
    while not (log.is_file() and "update" in log.read_text(errors="replace")):  # training has started
        assert sweep_process.poll() is None and time.monotonic() < deadline, sweep_process.communicate()
        time.sleep(0.5)
    spec = str(tmp_path / "runs/long/jobs/gciql-seed_0.json")
    os.kill(sweep_process.pid, signal.SIGTERM)
    try:
        out, err = sweep_process.communicate(timeout=120)
    except subprocess.TimeoutExpired:  # say which process hung and where, then clean up
        stuck = _process_tree(sweep_process.pid)
        for pid in stuck:
            os.kill(int(pid), signal.SIGKILL)
        out, err = sweep_process.communicate()
        pytest.fail(f"no exit 120 s after SIGTERM; processes {stuck}; stdout {out!r}; stderr {err!r}; "
                    f"job log {log.read_text(errors='replace')[-1500:]!r}")  # fmt: skip
    assert sweep_process.returncode == 130, (out, err)
    assert "STOPPED gciql-seed_0 (checkpoint saved)" in out and "the same command resumes" in err
    assert (tmp_path / "runs/long/gciql/seed_0/checkpoints/latest.pt").is_file()
    jobs_left = []
    for proc in Path("/proc").iterdir():
        try:
            if proc.name.isdigit() and spec in (proc / "cmdline").read_bytes().decode(errors="replace"):
                jobs_left.append(proc.name)
        except OSError:
            continue
    assert not jobs_left
