"""One job of a sweep, run in its own process: make a recipe's data, or train and evaluate one run.

A training job builds the run's TrainConfig (``resolve.train_config``), trains it with
``hecrl_agents.train.Trainer`` (which resumes from ``latest.pt``), times every evaluation, runs the
extra evaluations of its methods on the final (or best) checkpoint (test-time variants, factoredness,
generalisation; each cached under ``RUN/extras/`` so a restart skips what is done) and writes the
results. The job's thread count is set before any work, so jobs side by side never oversubscribe.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hecrl_agents.experiments import resolve
from hecrl_agents.experiments.results import machine, now, write_result

THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


@dataclass
class JobSpec:
    """What one job does; JSON-serialisable so any launcher can ship it."""

    kind: str
    """data (make a recipe's dataset) or run (train and evaluate one (method, seed))."""
    experiment: str
    """Path of the experiment file."""
    threads: int
    """Torch (and OpenMP/MKL) threads of the job."""
    runs_dir: str
    """Root of run directories."""
    datasets_dir: str
    """Root of recipe datasets."""
    results_dir: str
    """Root of the results JSON/CSV files."""
    device: str = "cpu"
    """cpu or cuda."""
    recipe: str | None = None
    """kind=data: the recipe's name."""
    method: str | None = None
    """kind=run: the trained method."""
    seed: int | None = None
    """kind=run: the seed."""
    keep_checkpoints: bool = False
    """kind=run: keep every evaluation's checkpoint (TrainConfig.keep_checkpoints)."""
    cwd: str | None = None
    """Folder the relative paths above are relative to (the sweep's); the job starts there."""

    @property
    def name(self) -> str:
        return f"data-{self.recipe}" if self.kind == "data" else f"{self.method}-seed_{self.seed}"

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self))

    @classmethod
    def from_json(cls, text: str) -> JobSpec:
        return cls(**json.loads(text))


def thread_environment(threads: int) -> dict[str, str]:
    return dict.fromkeys(THREAD_VARIABLES, str(threads))


def configure_threads(threads: int) -> None:
    """This process (and the processes it starts) use ``threads`` threads."""
    import torch

    os.environ.update(thread_environment(threads))
    torch.set_num_threads(threads)


def run_job(spec: JobSpec) -> dict:
    """Run one job in this process; returns a short outcome (also what launchers report)."""
    configure_threads(spec.threads)
    if spec.cwd:  # Ray workers and cluster jobs may start elsewhere
        os.chdir(spec.cwd)
    experiment = resolve.load_experiment(spec.experiment)
    started = time.perf_counter()
    if spec.kind == "data":
        from hecrl_agents.experiments.datasets import ensure_dataset

        root = ensure_dataset(experiment, spec.recipe, spec.datasets_dir, spec.threads, spec.device)
        return {"job": spec.name, "dataset": str(root), "seconds": time.perf_counter() - started}
    if spec.kind != "run":
        raise ValueError(f"job kind {spec.kind!r}: expected data or run")
    from hecrl_agents.malloc import tune_malloc

    tune_malloc()  # as hecrl-train does: faster on CPU
    runs = resolve.plan_runs(
        experiment, [spec.seed], spec.runs_dir, spec.datasets_dir, spec.device, methods=[spec.method]
    )
    run = next(r for r in runs if r.method == spec.method)
    if spec.keep_checkpoints:  # how the run is kept, not what it computes (left out of its fingerprint)
        run = dataclasses.replace(run, config=dataclasses.replace(run.config, keep_checkpoints=True))
    written = train_and_evaluate(experiment, run, spec)
    return {"job": spec.name, "results": [str(p) for p in written], "seconds": time.perf_counter() - started}


STOPPED_EXIT = 75  # a job stopped by a signal after saving its checkpoint (EX_TEMPFAIL: run it again)


def run_job_file(path: str) -> None:
    """Entry of a local job process: read the spec, run it, write ``<spec>.outcome.json``. A job
    stopped by SIGTERM or Ctrl-C (its trainer saved the current update) exits with ``STOPPED_EXIT``
    and one line, not a traceback: the launcher reports it as stopped, not failed."""
    spec_path = Path(path)
    try:
        outcome = run_job(JobSpec.from_json(spec_path.read_text()))
    except KeyboardInterrupt as stop:
        print(f"job stopped ({stop or 'interrupted'}); the same sweep resumes it", flush=True)
        raise SystemExit(STOPPED_EXIT) from None
    spec_path.with_suffix(".outcome.json").write_text(json.dumps(outcome, indent=2))


# ----- training -----
def _timed_trainer(config, on_evaluation=None, variants: dict | None = None):
    """A Trainer whose evaluations record the run's cumulative wall time and their own duration, then
    call ``on_evaluation(history)`` (the sweep writes the run's result so far). ``variants`` {method:
    sgiql settings}: test-time variants evaluated after each of its evaluations, under
    ``history[i]["variants"][method]`` (methods with ``curve = true``)."""
    from hecrl_agents.train import Trainer

    variants = variants or {}

    class TimedTrainer(Trainer):
        def run(self) -> dict:
            self._segment_start, self._prior = time.perf_counter(), None
            return super().run()

        def evaluate(self) -> dict:
            if self._prior is None:  # the first evaluation of this process: continue the saved clock
                last = self.history[-1] if self.history else {}
                self._prior = (last.get("wall_seconds", 0.0), last.get("eval_seconds_total", 0.0))
                self._eval_total = self._prior[1]
            started = time.perf_counter()
            metrics = super().evaluate()  # the dict also appended to self.history (saved in checkpoints)
            for name, settings in variants.items():
                metrics.setdefault("variants", {})[name] = self.evaluate_variant(name, settings)
            metrics["eval_seconds"] = time.perf_counter() - started
            self._eval_total += metrics["eval_seconds"]
            metrics["eval_seconds_total"] = self._eval_total
            metrics["wall_seconds"] = self._prior[0] + time.perf_counter() - self._segment_start
            if on_evaluation is not None:
                on_evaluation(self.history)
            return metrics

        def evaluate_variant(self, name: str, settings: dict) -> dict:
            """The same protocol with the variant's test-time settings; the agent is restored after."""
            before = {key: getattr(self.agent.sgiql, key) for key in settings}
            started = time.perf_counter()
            try:
                for key, value in settings.items():
                    setattr(self.agent.sgiql, key, value)
                result = self.run_evaluation(self.out / "eval" / f"step_{self.step}" / name)
            finally:
                for key, value in before.items():
                    setattr(self.agent.sgiql, key, value)
            return {**result, "step": self.step, "eval_seconds": time.perf_counter() - started}

    return TimedTrainer(config)


def curve_variants(experiment, run: resolve.Run) -> dict[str, dict]:
    """{method: sgiql settings} of the run's derived methods evaluated along its curve (``curve``)."""
    from hecrl_agents.evaluate import VARIANTS

    methods = experiment.methods
    return {m: VARIANTS[methods[m].variant] for m in run.derived if methods[m].curve}


def train_and_evaluate(experiment, run: resolve.Run, spec: JobSpec) -> list[Path]:
    from hecrl_agents.experiments.datasets import ensure_dataset

    root = ensure_dataset(experiment, run.recipe, spec.datasets_dir, spec.threads, spec.device)
    check_protocol(run)
    marker = json.loads((root / "recipe.json").read_text())

    curves = curve_variants(experiment, run)

    def partial(history: list[dict]) -> None:
        """The trained method's result so far (``done: false``), and its curve variants': curves of
        unfinished runs can be read, and committed, while the sweep that resumes them is still to come."""
        if history and history[-1]["step"] < run.config.steps:
            for name in [run.method, *curves]:
                result = _result(experiment, run, spec, marker, [dict(h) for h in history], name)
                if result["evaluations"]:
                    result.update(final=result["evaluations"][-1], done=False)
                    write_result(spec.results_dir, result)

    trainer = _timed_trainer(run.config, on_evaluation=partial, variants=curves)
    trainer.run()
    history = [dict(h) for h in trainer.history]
    checkpoint = run.run_dir / "checkpoints" / f"{_checkpoint_name(experiment)}.pt"
    written = []
    for name in [run.method, *run.derived]:
        method = experiment.methods[name]
        result = _result(experiment, run, spec, marker, history, name)
        extras = run_extras(experiment, run, name, checkpoint, spec.device)
        if method.from_method and not method.curve:  # one evaluation of the final checkpoint
            final = extras.pop("final")
            final["step"] = final.get("checkpoint_step", run.config.steps)
            result["evaluations"] = [final]
            result["budget"]["variant_eval_seconds"] = final.get("eval_seconds")
            result["videos"] = _videos(run.run_dir, run.run_dir / "extras" / name / "eval")
        result["final"] = result["evaluations"][-1] if result["evaluations"] else {}
        result.update(extras)
        result["done"] = True
        written.append(write_result(spec.results_dir, result))
        folder = run.run_dir if name == run.method else run.run_dir / "extras" / name
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "result.json").write_text(json.dumps(result, indent=2, default=float))
    return written


def _result(experiment, run: resolve.Run, spec: JobSpec, marker: dict, history: list[dict], name: str):
    """The result of method ``name`` of a run from its evaluation ``history`` (its last row: the
    updates done so far), without the variant evaluations and extras of a finished run."""
    method = experiment.methods[name]
    transitions = int(marker.get("transitions", {}).get("train", 0))
    last = history[-1]["step"] if history else None
    videos = run.run_dir / "eval" / f"step_{last}"
    evaluations = [{k: v for k, v in h.items() if k != "variants"} for h in history]
    if method.curve:  # the variant's own evaluations, made beside the trained method's
        evaluations = [h["variants"][name] for h in history if name in h.get("variants", {})]
        videos = videos / name
    return {
        "schema": 1,
        "experiment": experiment.name,
        "title": experiment.title,
        "experiment_file": str(experiment.path),
        "method_order": list(experiment.methods),
        "env_id": experiment.env,
        "modality": experiment.modality,
        "metric": experiment.paper.metric,
        "paper_row": experiment.paper.row,
        "seed": run.seed,
        "trained_method": run.method,
        "fingerprint": resolve.fingerprint(experiment, run),
        "config": dataclasses.asdict(run.config),
        "dataset": {
            "recipe": run.recipe,
            "settings": marker.get("settings"),
            "transitions": marker.get("transitions", {}),
        },
        "machine": machine(spec.device),
        "run_dir": str(run.run_dir),
        "training": training_curves(run.run_dir),
        "method": name,
        "label": method.label or name,
        "variant": method.variant,
        "paper": dict(method.paper),
        "budget": {
            "transitions": transitions,
            "updates": last if last is not None else run.config.steps,  # done so far
            "target_updates": run.config.steps,
            "batch_size": run.config.batch_size,
            "eval_every": run.config.eval_every,
            "eval_episodes": run.config.eval.episodes,
            "wall_seconds": history[-1].get("wall_seconds") if history else None,
            "eval_seconds": history[-1].get("eval_seconds_total") if history else None,
        },
        "created": now(),
        "evaluations": evaluations,
        "videos": _videos(run.run_dir, videos),
    }


# evaluation settings that change what an evaluation measures (videos and eval_every do not)
PROTOCOL_KEYS = ("episodes", "max_steps", "seed", "env_id")


def check_protocol(run: resolve.Run) -> None:
    """Refuse to extend a run whose earlier evaluations used another protocol (the curve would mix them)."""
    saved = run.run_dir / "config.json"
    if not saved.is_file() or not (run.run_dir / "checkpoints" / "latest.pt").is_file():
        return
    before = json.loads(saved.read_text()).get("eval", {})
    now = dataclasses.asdict(run.config.eval)
    changed = [k for k in PROTOCOL_KEYS if before.get(k) != now[k]]
    if changed:
        from hecrl_agents.experiments.schema import ExperimentError

        detail = ", ".join(f"eval.{k} {before.get(k)!r} -> {now[k]!r}" for k in changed)
        raise ExperimentError(
            f"{run.run_dir} holds evaluations made with another protocol ({detail}); its curve would mix "
            "them: move that run directory away (or give the method another name) to start afresh"
        )


def training_curves(run_dir: Path, points: int = 50) -> dict[str, list[list[float]]]:
    """The run's logged training scalars (losses, values, grad norms), at most ``points`` per tag."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    folder = run_dir / "tensorboard"
    if not folder.is_dir():
        return {}
    events = EventAccumulator(str(folder), size_guidance={"scalars": 0})
    events.Reload()
    curves = {}
    for tag in events.Tags().get("scalars", []):
        if not tag.startswith("train/"):
            continue
        by_step = {e.step: e.value for e in events.Scalars(tag)}  # a resumed run logs some steps twice
        steps = sorted(by_step)
        keep = sorted({steps[round(i)] for i in np.linspace(0, len(steps) - 1, min(points, len(steps)))})
        curves[tag.removeprefix("train/")] = [[step, float(by_step[step])] for step in keep]
    return curves


def _checkpoint_name(experiment) -> str:
    return "latest" if experiment.evaluation.extras_checkpoint == "final" else "best"


def _videos(run_dir: Path, folder: Path) -> list[str]:
    return [str(p.relative_to(run_dir)) for p in sorted(folder.glob("*.mp4"))] if folder.is_dir() else []


# ----- extra evaluations -----
def run_extras(experiment, run: resolve.Run, name: str, checkpoint: Path, device: str = "cpu") -> dict:
    """The variant's final evaluation (derived methods), factoredness and generalisation of ``name``."""
    method = experiment.methods[name]
    folder = run.run_dir / "extras" / name
    out = {}
    if method.from_method and not method.curve:
        out["final"] = _cached(
            folder / "final.json", lambda: _variant_eval(method, checkpoint, folder, device)
        )
    if "factoredness" in method.extras:
        pairs = experiment.evaluation.factoredness_pairs
        out["factoredness"] = _cached(
            folder / "factoredness.json", lambda: _factoredness(method, checkpoint, pairs, device)
        )
    if "generalisation" in method.extras:
        targets = resolve.generalisation_targets(experiment)
        out["generalisation"] = _cached(
            folder / "generalisation.json",
            lambda: _generalisation(method, checkpoint, targets, folder, device),
        )
    return out


def _cached(path: Path, compute):
    if path.is_file():
        return json.loads(path.read_text())
    started = time.perf_counter()
    value = compute()
    if isinstance(value, dict):
        value["eval_seconds"] = time.perf_counter() - started
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(value, indent=2, default=float))
    tmp.replace(path)
    return value


def _load(method, checkpoint: Path, device: str):
    """The checkpoint's agent with the method's test-time variant applied."""
    from hecrl_agents.evaluate import VARIANTS
    from hecrl_agents.train import load_agent

    agent, saved = load_agent(checkpoint, device)
    if method.variant:
        for key, value in VARIANTS[method.variant].items():
            setattr(agent.sgiql, key, value)
    return agent, saved


def _eval_config(saved: dict, **changes):
    from hecrl_agents.config import EvalConfig

    return dataclasses.replace(EvalConfig(**saved["config"]["eval"]), **changes)


def _variant_eval(method, checkpoint: Path, folder: Path, device: str) -> dict:
    import torch

    from hecrl_agents.evaluate import evaluate

    agent, saved = _load(method, checkpoint, device)
    with torch.no_grad():
        metrics = evaluate(
            agent,
            saved["env_id"],
            saved["env_kwargs"],
            _eval_config(saved),
            folder / "eval",
            encoder=saved.get("encoder"),
        )
    return {**metrics, "checkpoint_step": saved["step"]}


def _factoredness(method, checkpoint: Path, pairs: int, device: str) -> dict:
    import torch

    from hecrl_agents.generalisation import factoredness

    agent, saved = _load(method, checkpoint, device)
    with torch.no_grad():
        result = factoredness(agent, saved["env_id"], saved["env_kwargs"], pairs)
    return {**result, "checkpoint_step": saved["step"]}


def _generalisation(method, checkpoint: Path, targets, folder: Path, device: str) -> list[dict]:
    import torch

    from hecrl_agents.evaluate import evaluate
    from hecrl_data.envs import qualified_env_id

    agent, saved = _load(method, checkpoint, device)
    # the subgoal budget lives in SGIQLConfig (EC-SGIQL) or in IQLConfig (HIQL)
    budget = getattr(agent, "sgiql", None) or (
        agent.config if getattr(agent, "hierarchical", False) else None
    )
    trained = None if budget is None else budget.num_subgoals
    rows = []
    for target in targets:
        if budget is not None:
            budget.num_subgoals = target.num_subgoals or trained
        config = _eval_config(saved, max_steps=target.max_steps, env_id=None)
        env_id = qualified_env_id(target.env)
        with torch.no_grad():
            metrics = evaluate(
                agent, env_id, saved["env_kwargs"], config, folder / f"objects_{target.objects}"
            )
        rows.append(
            {
                **metrics,
                "objects": target.objects,
                "env_id": env_id,
                "max_steps": target.max_steps,
                "num_subgoals": None if budget is None else budget.num_subgoals,
                "paper_row": target.paper_row,
                "checkpoint_step": saved["step"],
            }
        )
    return rows
