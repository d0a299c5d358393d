"""Where a sweep's jobs run: local processes, SLURM (through submitit) or Ray.

Every launcher takes a list of ``JobSpec`` and returns one ``Outcome`` per job, in order. Jobs run
``jobs.run_job`` in a process of their own with their thread count set (environment variables for
the libraries that read them at start, ``torch.set_num_threads`` in the job), so jobs x threads never
exceeds the cores the sweep was given.

- ``local``: at most ``jobs`` child processes of this Python at a time, each logging to
  ``<jobs_dir>/<job>.log``.
- ``slurm``: submitit's AutoExecutor (``cluster="local"`` runs the same code path on this machine,
  as the tests do); one array of ``cpus_per_task = threads`` tasks, ``slurm_array_parallelism = jobs``.
- ``ray``: one task per job with ``num_cpus = threads`` on the cluster at ``address``, or on a local
  cluster of ``jobs x threads`` CPUs started for the sweep.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from hecrl_agents.experiments.jobs import STOPPED_EXIT, JobSpec, run_job, thread_environment
from hecrl_agents.stop_signals import handle_stop_signals, signal_name

LAUNCHERS = ("local", "slurm", "ray")


@dataclass
class SlurmConfig:
    """SLURM settings of ``--launcher slurm`` (submitit)."""

    partition: str | None = None
    """Partition (submitit's slurm_partition); None: the cluster's default."""
    time_min: int = 240
    """Wall-clock limit per job in minutes."""
    mem_gb: int | None = None
    """Memory per job; None: the cluster's default."""
    gpus_per_node: int = 0
    """GPUs per job (use with --device cuda)."""
    account: str | None = None
    """Account to charge (slurm_account)."""
    cluster: str | None = None
    """submitit cluster: None detects SLURM; local runs the jobs on this machine through submitit."""


@dataclass
class RayConfig:
    """Ray settings of ``--launcher ray``."""

    address: str | None = None
    """Address of a running Ray cluster (e.g. auto); None starts a local one for the sweep."""


@dataclass
class Outcome:
    """How one job ended."""

    job: str
    ok: bool
    detail: dict = field(default_factory=dict)
    error: str = ""
    log: str = ""
    stopped: bool = False
    """Stopped by a signal with its checkpoint saved (not failed: the same sweep resumes it)."""


def say(message: str) -> None:
    print(message, flush=True)


# ----- local processes -----
STOP_GRACE_SECONDS = 300
"""How long a stopped sweep waits for its local jobs to finish their update in progress and save."""


class LocalLauncher:
    """Jobs as child processes of this interpreter, at most ``jobs`` at a time."""

    def __init__(self, jobs: int, jobs_dir: Path):
        self.jobs = max(1, jobs)
        self.jobs_dir = jobs_dir

    def _start(self, spec: JobSpec) -> tuple[subprocess.Popen, Path, object]:
        self.jobs_dir.mkdir(parents=True, exist_ok=True)
        spec_path = self.jobs_dir / f"{spec.name}.json"
        spec_path.write_text(spec.to_json())
        spec_path.with_suffix(".outcome.json").unlink(missing_ok=True)
        log = spec_path.with_suffix(".log")
        env = {**os.environ, **thread_environment(spec.threads), "PYTHONUNBUFFERED": "1"}
        env.setdefault("TQDM_MININTERVAL", "30")  # progress bars in a log file: a line every 30 s
        code = f"from hecrl_agents.experiments.jobs import run_job_file; run_job_file({str(spec_path)!r})"
        handle = log.open("a")
        process = subprocess.Popen(
            [sys.executable, "-c", code], stdout=handle, stderr=subprocess.STDOUT, env=env, cwd=os.getcwd()
        )
        return process, spec_path, handle

    def run(self, specs: list[JobSpec]) -> list[Outcome]:
        """Run ``specs``, at most ``jobs`` at once. SIGTERM or Ctrl-C stops every running job (each saves
        its checkpoint) and then raises KeyboardInterrupt. The signals only set a flag that the loop reads
        between its steps: raised inside ``Popen.poll`` a KeyboardInterrupt can leave the Popen's waitpid
        lock held, and the ``wait`` that follows then blocks forever (the sweep hung so)."""
        signals: list[int] = []
        outcomes: dict[int, Outcome] = {}
        running: dict[int, tuple] = {}
        with handle_stop_signals(lambda signum, frame: signals.append(signum)):
            try:
                self._run_until_stopped(specs, signals, outcomes, running)
            except KeyboardInterrupt:  # not through the handler (off the main thread): stop all the same
                signals.append(signal.SIGINT)
            if signals:
                self._stop(running, specs, signals)
                raise KeyboardInterrupt(signal_name(signals[0]))
        return [outcomes[i] for i in range(len(specs))]

    def _run_until_stopped(self, specs: list[JobSpec], signals: list, outcomes: dict, running: dict) -> None:
        """Start, watch and record jobs until all are done or a stop signal has come."""
        import json

        waiting = list(enumerate(specs))
        while (waiting or running) and not signals:
            while waiting and len(running) < self.jobs and not signals:
                index, spec = waiting.pop(0)
                process, spec_path, handle = self._start(spec)
                running[index] = (process, spec_path, handle, time.perf_counter())
                say(f"started {spec.name} ({spec.threads} threads; log {spec_path.with_suffix('.log')})")
            for index, (process, spec_path, handle, started) in list(running.items()):
                if process.poll() is None:
                    continue
                handle.close()
                del running[index]
                log = str(spec_path.with_suffix(".log"))
                result = spec_path.with_suffix(".outcome.json")
                minutes = (time.perf_counter() - started) / 60
                if process.returncode == 0 and result.is_file():
                    outcomes[index] = Outcome(
                        specs[index].name, True, json.loads(result.read_text()), log=log
                    )
                    say(f"finished {specs[index].name} in {minutes:.1f} min")
                elif process.returncode == STOPPED_EXIT:
                    error = f"stopped by a signal after {minutes:.1f} min; the same sweep resumes it"
                    outcomes[index] = Outcome(specs[index].name, False, error=error, log=log, stopped=True)
                    say(f"STOPPED {specs[index].name} ({log}): {error}")
                else:
                    error = f"exit code {process.returncode}; the end of {log}:\n{_tail(log)}"
                    outcomes[index] = Outcome(specs[index].name, False, error=error, log=log)
                    say(f"FAILED {specs[index].name} after {minutes:.1f} min ({log})")
            time.sleep(0.2)

    def _stop(self, running: dict, specs: list[JobSpec], signals: list[int]) -> None:
        """SIGTERM to every running job, then wait for each to save and exit: at most STOP_GRACE_SECONDS
        in all, cut short by a second signal; a job still running then is killed, and the sweep says so."""
        first = len(signals)
        for process, *_ in running.values():  # only the processes this launcher started
            process.terminate()  # a training job saves its checkpoint at the update in progress
        deadline = time.monotonic() + STOP_GRACE_SECONDS
        for index, (process, spec_path, handle, _) in running.items():
            while process.poll() is None and time.monotonic() < deadline and len(signals) == first:
                time.sleep(0.2)
            if process.poll() is None:  # never hang the sweep on a job that does not stop
                process.kill()
                process.wait()
                why = "a second signal" if len(signals) > first else f"{STOP_GRACE_SECONDS} s"
                how = (
                    f"still running after {why}, killed; its last checkpoint resumes it; see "
                    f"{spec_path.with_suffix('.log')}"
                )
            elif process.returncode == STOPPED_EXIT:
                how = "checkpoint saved"
            else:
                how = f"exit code {process.returncode}"
            handle.close()
            say(f"STOPPED {specs[index].name} ({how})")


def _tail(path: str, lines: int = 15) -> str:
    """The last non-empty lines of a log (progress bars' carriage returns become line breaks)."""
    if not Path(path).is_file():
        return ""
    text = Path(path).read_text(errors="replace").replace("\r", "\n")
    return "\n".join([line for line in text.splitlines() if line.strip()][-lines:])


# ----- SLURM through submitit -----
def _require(module: str, extra: str):
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as error:
        raise RuntimeError(
            f"--launcher {extra} needs {module}, which is not installed: pip install 'hecrl-agents[{extra}]'"
        ) from error


class SubmititLauncher:
    """Jobs through submitit: a SLURM array, or submitit's local executor with ``cluster="local"``."""

    def __init__(self, jobs: int | None, threads: int, folder: Path, slurm: SlurmConfig):
        self.submitit = _require("submitit", "slurm")
        self.jobs, self.threads, self.folder, self.slurm = jobs, threads, folder, slurm

    def _executor(self):
        executor = self.submitit.AutoExecutor(folder=str(self.folder / "%j"), cluster=self.slurm.cluster)
        exports = [f"export {k}={v}" for k, v in thread_environment(self.threads).items()]
        executor.update_parameters(
            timeout_min=self.slurm.time_min,
            cpus_per_task=self.threads,
            gpus_per_node=self.slurm.gpus_per_node or None,
            mem_gb=self.slurm.mem_gb,
            slurm_partition=self.slurm.partition,
            slurm_account=self.slurm.account,
            slurm_array_parallelism=self.jobs,
            slurm_setup=exports,
            name="hecrl-sweep",
        )
        return executor

    def run(self, specs: list[JobSpec]) -> list[Outcome]:
        executor = self._executor()
        local = executor.cluster in ("local", "debug")
        # submitit's local executor starts every job at once: submit in groups of `jobs` there
        group = (self.jobs or 1) if local else len(specs)
        outcomes = []
        for start in range(0, len(specs), max(1, group)):
            chunk = specs[start : start + group]
            with executor.batch():
                submitted = [executor.submit(run_job, spec) for spec in chunk]
            for spec, job in zip(chunk, submitted, strict=True):
                say(f"submitted {spec.name} as {executor.cluster} job {job.job_id}")
            for spec, job in zip(chunk, submitted, strict=True):
                log = str(job.paths.stdout)
                try:
                    outcomes.append(Outcome(spec.name, True, job.result(), log=log))
                    say(f"finished {spec.name}")
                except (
                    self.submitit.core.utils.FailedJobError,
                    self.submitit.core.utils.UncompletedJobError,
                ) as error:
                    outcomes.append(Outcome(spec.name, False, error=str(error)[-3000:], log=log))
                    say(f"FAILED {spec.name} ({log})")
        return outcomes


# ----- Ray -----
class RayLauncher:
    """One Ray task per job, ``num_cpus = threads`` each."""

    def __init__(self, jobs: int, threads: int, config: RayConfig):
        if config.address is None:
            # A local cluster's workers run this interpreter; Ray's `uv run` hook would instead start
            # each worker with `uv run` in a copy of the working directory (slow, and it fails here).
            os.environ.setdefault("RAY_ENABLE_UV_RUN_RUNTIME_ENV", "0")
        self.ray = _require("ray", "ray")
        self.jobs, self.threads, self.config = jobs, threads, config

    def run(self, specs: list[JobSpec]) -> list[Outcome]:
        ray = self.ray
        started_here = not ray.is_initialized()
        if started_here:
            if self.config.address:
                ray.init(address=self.config.address)
            else:
                ray.init(num_cpus=self.jobs * self.threads, include_dashboard=False, log_to_driver=False)
        try:
            task = ray.remote(num_cpus=self.threads, max_retries=0)(run_job).options(
                runtime_env={"env_vars": thread_environment(self.threads)}
            )
            refs = [task.remote(spec) for spec in specs]
            for spec in specs:
                say(f"submitted {spec.name} to Ray")
            outcomes = []
            for spec, ref in zip(specs, refs, strict=True):
                try:
                    outcomes.append(Outcome(spec.name, True, ray.get(ref)))
                    say(f"finished {spec.name}")
                except ray.exceptions.RayError as error:
                    outcomes.append(Outcome(spec.name, False, error=str(error)[-3000:]))
                    say(f"FAILED {spec.name}")
            return outcomes
        finally:
            if started_here:
                ray.shutdown()
