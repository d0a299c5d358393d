"""Offline training of GCIQL, HIQL, EC-IQL, EC-SGIQL or EC-Diffuser on a hecrl-data dataset (``Trainer``;
the ``hecrl-train`` command is ``hecrl_agents.cli.train``), and building or loading agents.

The run directory (``out``) holds ``config.json``, ``checkpoints/{latest,best}.pt`` (and
``update_<n>.pt`` of every evaluation with ``keep_checkpoints``), ``tensorboard/``
and ``eval/step_<n>/`` (metrics.json and videos). Running the same command again resumes from
``latest.pt``: networks, optimisers, the step counter and the sampler's random state, so the resumed
run draws the same batches and makes the same updates as an uninterrupted one.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from hecrl_agents.compiled import compile_agent, should_compile
from hecrl_agents.config import (
    ENTITY_AGENTS,
    ConfigError,
    TrainConfig,
    config_from_dict,
    flatten_keys,
    to_dict,
)
from hecrl_agents.diagnostics import probe, probe_pairs
from hecrl_agents.ec_agents import ECIQL, ECSGIQL
from hecrl_agents.ec_diffuser import ECDiffuser, window_limits
from hecrl_agents.evaluate import evaluate
from hecrl_agents.iql import GCIQL, HIQL, TEST_TIME_IQL
from hecrl_agents.normalizer import ObsNormalizer
from hecrl_agents.stop_signals import handle_stop_signals, signal_name
from hecrl_data.dataset import Dataset
from hecrl_data.sampler import GoalConditionedSampler, SamplerConfig
from hecrl_data.stats import dataset_stats
from hecrl_data.storage import FrameStore
from hecrl_data.windows import WindowSampler

AGENT_CLASSES = {
    "gciql": GCIQL,
    "hiql": HIQL,
    "ec-iql": ECIQL,
    "ec-sgiql": ECSGIQL,
    "ec-diffuser": ECDiffuser,
}
OBS_KEY = "observations/observation"
POSTFIX = ("value/mean", "actor/loss", "diffuser/loss", "goal_actor/loss", "loss")  # shown on the bar


def resolve_device(name: str) -> torch.device:
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(
            f"device={name!r} but CUDA is not available here (torch {torch.__version__}); use --device cpu"
        )
    if name != "cpu" and not name.startswith("cuda"):
        raise ConfigError(f"device={name!r}: expected cpu or cuda[:N]")
    return torch.device(name)


def make_agent(config: TrainConfig, obs_shape: tuple, action_dim: int, stats, seed: int = 0):
    """An untrained agent of ``config.agent``; ``stats`` is an ObsNormalizer (IQL family) or the
    min/max dict of EC-Diffuser."""
    try:
        if config.agent == "ec-diffuser":
            return ECDiffuser(obs_shape, action_dim, stats, config.ecd, seed=seed)
        if config.agent == "ec-iql":
            return ECIQL(obs_shape, action_dim, stats, config.iql, seed=seed, eit=config.eit)
        if config.agent == "ec-sgiql":
            return ECSGIQL(
                obs_shape, action_dim, stats, config.iql, seed=seed, eit=config.eit, sgiql=config.sgiql
            )
        return AGENT_CLASSES[config.agent](obs_shape, action_dim, stats, config.iql, seed=seed)
    except ValueError as error:
        raise ConfigError(f"agent={config.agent}: {error}") from error


def build_agent(config: TrainConfig, dataset: Dataset, device: torch.device, store: FrameStore | None = None):
    """An untrained agent sized for ``dataset``, its normalisation statistics streamed from the sampler's
    ``store`` when it holds the keys (no second pass over the data), else from the episode files."""
    spec = dataset.keys().get(OBS_KEY)
    if spec is None:
        raise ConfigError(f"{dataset.root} has no {OBS_KEY!r}")
    if np.dtype(spec["dtype"]).kind == "u":
        raise ConfigError(
            f"{dataset.root} holds image observations {spec['shape']}; "
            "the agents train on states or on encoded latents"
        )
    if config.agent in ENTITY_AGENTS and len(spec["shape"]) != 2:
        raise ConfigError(
            f"agent={config.agent} needs entity observations (M, F); {dataset.root} has {spec['shape']}"
        )

    def key_stats(key: str):
        if store is not None and key in store.arrays:
            return store.stats(key)
        return dataset_stats(dataset, key, "train")

    if config.agent == "ec-diffuser":
        stats = window_limits(key_stats(OBS_KEY), key_stats("actions"))
    else:
        stats = ObsNormalizer.from_stats(key_stats(OBS_KEY))
    action_dim = dataset.keys()["actions"]["shape"][0]
    return make_agent(config, tuple(spec["shape"]), action_dim, stats, seed=config.seed).to(device)


def load_agent(path: str | Path, device: str = "cpu"):
    """The agent stored in a checkpoint written by ``hecrl-train``, and the checkpoint dict."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    checkpoint = torch.load(path, map_location=resolve_device(device), weights_only=False)
    config = config_from_dict(checkpoint["config"])
    shape, action_dim = tuple(checkpoint["obs_shape"]), checkpoint["action_dim"]
    f = shape[-1]
    if config.agent == "ec-diffuser":
        ones = {"obs_min": -np.ones(f), "obs_max": np.ones(f)}
        stats = {**ones, "action_min": -np.ones(action_dim), "action_max": np.ones(action_dim)}
    else:
        stats = ObsNormalizer(np.zeros(f), np.ones(f))  # the real statistics are in the state dict
    agent = make_agent(config, shape, action_dim, stats)
    agent.load_checkpoint(checkpoint)
    return agent.to(resolve_device(device)).eval(), checkpoint


# EC-SGIQL settings that only shape test-time subgoal selection: free to change when a run resumes.
TEST_TIME_SGIQL = (
    "num_samples",
    "subgoal_interval",
    "reachability_threshold",
    "num_subgoals",
    "use_filter",
    "disable_subgoals",
    "strict_ties",
    "sample_seed",
)


def _training_settings(config: dict, free: tuple[str, ...]) -> dict:
    out = {k: v for k, v in config.items() if k not in free}
    if isinstance(out.get("iql"), dict):
        out["iql"] = {k: v for k, v in out["iql"].items() if k not in TEST_TIME_IQL}
    if isinstance(out.get("sgiql"), dict):
        out["sgiql"] = {k: v for k, v in out["sgiql"].items() if k not in TEST_TIME_SGIQL}
    return out


class Trainer:
    """Owns one run: dataset, sampler, agent, logging, evaluation and checkpoints."""

    def __init__(self, config: TrainConfig):
        self.config = config
        self.device = resolve_device(config.device)
        self.out = Path(config.out)
        self.dataset = Dataset(config.dataset)
        data = config.data
        limit = None if data.resident_limit_gb is None else int(data.resident_limit_gb * 1e9)
        storage = {"storage": data.storage, "cache_dir": data.cache_dir, "resident_limit": limit}
        if config.agent == "ec-diffuser":
            self.sampler = WindowSampler(
                self.dataset, config.ecd.horizon, batch_size=config.batch_size, seed=config.seed, **storage
            )
        else:
            sampler_config = SamplerConfig(batch_size=config.batch_size, subgoal_steps=config.subgoal_steps)
            self.sampler = GoalConditionedSampler(self.dataset, sampler_config, seed=config.seed, **storage)
        self.agent = build_agent(config, self.dataset, self.device, store=self.sampler.store)
        try:
            should_compile(config.compile, config.steps)  # checks the value before any work
        except ValueError as error:
            raise ConfigError(str(error)) from error
        self.compiled = False
        self.step = 0
        self.best_success = -1.0
        self.history: list[dict] = []
        self._probe_pairs = None  # made at the first evaluation

    # ----- checkpoints -----
    def checkpoint_path(self, name: str) -> Path:
        return self.out / "checkpoints" / f"{name}.pt"

    def save(self, name: str) -> None:
        checkpoint = self.agent.checkpoint()
        checkpoint.update(
            config=to_dict(self.config),
            env_id=self.dataset.env_id,
            env_kwargs=self.dataset.env_kwargs,
            encoder=self.dataset.metadata.get("encoder"),  # latent datasets: how to encode the env's pixels
            step=self.step,
            best_success=self.best_success,
            sampler_rng=self.sampler.rng.bit_generator.state,
            history=self.history,
        )
        path = self.checkpoint_path(name)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        torch.save(checkpoint, tmp)
        tmp.replace(path)  # a crash mid-save never leaves a torn checkpoint

    def try_resume(self) -> bool:
        path = self.checkpoint_path("latest")
        if not path.is_file():
            return False
        checkpoint = torch.load(path, map_location=self.device, weights_only=False)
        # may change on resume (data: where the arrays live; the batches are the same; out: a run
        # directory copied or moved elsewhere is the same run)
        free = (
            "out",
            "steps",
            "eval",
            "device",
            "eval_every",
            "keep_checkpoints",
            "videos_at",
            "log_every",
            "compile",
            "data",
            "probes",
        )
        # read back through this version's TrainConfig: a setting added since the run started takes its
        # default (the behaviour before it existed), so adding a switch never strands a run's checkpoints
        saved = flatten_keys(_training_settings(to_dict(config_from_dict(checkpoint["config"])), free))
        current = flatten_keys(_training_settings(to_dict(self.config), free))
        if saved != current:
            diff = [f"{k}: {saved.get(k)!r} -> {current.get(k)!r}" for k in sorted(current | saved)
                    if saved.get(k) != current.get(k)]  # fmt: skip
            raise ConfigError(
                f"{self.out} holds a run with different settings (saved -> now: {'; '.join(diff)}); "
                "use a new --out"
            )
        self.agent.load_checkpoint(checkpoint)
        self.step = checkpoint["step"]
        self.best_success = checkpoint["best_success"]
        self.sampler.rng.bit_generator.state = checkpoint["sampler_rng"]
        self.history = checkpoint["history"]
        return True

    # ----- the loop -----
    def evaluate(self) -> dict:
        metrics = self.run_evaluation(self.out / "eval" / f"step_{self.step}")
        metrics.update(self.probe())
        metrics["step"] = self.step
        self.history.append(metrics)
        return metrics

    def run_evaluation(self, folder: Path) -> dict:
        """One evaluation of the agent as it is now under the run's protocol; videos go to ``folder``."""
        cfg = self.config.eval
        if self.config.videos_at == "last" and self.step != self.config.steps:
            cfg = dataclasses.replace(cfg, videos=0)
        env_id = cfg.env_id or self.dataset.env_id
        encoder = self.dataset.metadata.get("encoder")
        return evaluate(self.agent, env_id, self.dataset.env_kwargs, cfg, folder, encoder=encoder)

    def probe(self) -> dict:
        """``probe_*`` numbers of ``hecrl_agents.diagnostics`` on validation pairs (``probes``; empty for
        agents without a critic, and for datasets without validation episodes)."""
        if not self.config.probes or not hasattr(self.agent, "critic") or not self.dataset.episodes("val"):
            return {}
        if self._probe_pairs is None:
            self._probe_pairs = probe_pairs(self.dataset, "val", pairs_per_episode=32, seed=0)
        return {f"probe_{k}": v for k, v in probe(self.agent, self._probe_pairs).items() if k != "pairs"}

    def run(self) -> dict:
        from torch.utils.tensorboard import SummaryWriter

        cfg = self.config
        self.out.mkdir(parents=True, exist_ok=True)
        resumed = self.try_resume()
        if should_compile(cfg.compile, cfg.steps - self.step, cfg.agent):
            compile_agent(self.agent)  # compiles at the first update (minutes on a CPU; then faster)
            self.compiled = True
        # stop signals from before the progress bar's first line (the sign a run has started) to the end
        with self.stop_signals():
            (self.out / "config.json").write_text(json.dumps(to_dict(cfg), indent=2))
            writer = SummaryWriter(str(self.out / "tensorboard"))
            bar = tqdm(
                total=cfg.steps,
                initial=self.step,
                desc=f"{cfg.agent} {'(resumed) ' if resumed else ''}{'(compiled) ' if self.compiled else ''}",
                unit="update",
                dynamic_ncols=True,
            )
            started, start_step = time.perf_counter(), self.step
            try:
                if resumed and self.evaluation_missing():  # stopped during the evaluation at this step
                    self.evaluate_and_checkpoint(writer, bar)
                elif resumed and self.kept_checkpoint_missing():  # latest.pt is this step's state
                    self.keep_checkpoint()
                while self.step < cfg.steps:
                    self._in_update = True
                    metrics = self.agent.update(self.sampler.sample())
                    self.step += 1
                    self._in_update = False
                    if self._stop_signal is not None:
                        raise KeyboardInterrupt(signal_name(self._stop_signal))
                    bar.update(1)
                    if self.step % cfg.log_every == 0 or self.step == cfg.steps:
                        for key, value in metrics.items():
                            writer.add_scalar(f"train/{key}", value, self.step)
                        rate = (self.step - start_step) / (time.perf_counter() - started)
                        writer.add_scalar("train/updates_per_second", rate, self.step)
                        shown = [k for k in POSTFIX if k in metrics]
                        bar.set_postfix({k.split("/")[0]: f"{metrics[k]:.3f}" for k in shown})
                    if self.step % cfg.eval_every == 0 or self.step == cfg.steps:
                        self.evaluate_and_checkpoint(writer, bar)
            except KeyboardInterrupt:
                self.save("latest")  # nothing lost: the same command resumes from this update
                bar.write(
                    f"stopped at update {self.step}: saved {self.checkpoint_path('latest')}; "
                    "the same command resumes from there"
                )
                raise
            finally:
                bar.close()
                writer.close()
        return self.history[-1] if self.history else {}

    def evaluate_and_checkpoint(self, writer, bar) -> None:
        """The evaluation at this step (when the agent can act), then the checkpoints."""
        if not self.can_act:  # a diffuser-only run: nothing to roll out yet
            self.save("latest")
            return
        result = self.evaluate()
        for key, value in result.items():
            if isinstance(value, dict):  # test-time variants evaluated beside it (an experiment's curve)
                for name, metrics in value.items():
                    for k, v in metrics.items():
                        writer.add_scalar(f"eval_{name}/{k}", v, self.step)
            else:
                writer.add_scalar(f"eval/{key}", value, self.step)
        success, fraction = result["success"], result["success_fraction"]
        bar.write(f"step {self.step}: success {success:.2f}, success fraction {fraction:.2f}")
        if result["success"] > self.best_success:
            self.best_success = result["success"]
            self.save("best")
        self.save("latest")
        if self.config.keep_checkpoints:
            self.keep_checkpoint()

    def keep_checkpoint(self) -> None:
        """``update_<step>.pt``: a copy of latest.pt, just saved at this step's evaluation."""
        kept = self.checkpoint_path(f"update_{self.step}")
        tmp = kept.with_suffix(".tmp")
        shutil.copyfile(self.checkpoint_path("latest"), tmp)
        tmp.replace(kept)

    def kept_checkpoint_missing(self) -> bool:
        """Whether this step was evaluated but its kept copy is not there (a run stopped between the
        evaluation and the copy, or keep_checkpoints switched on when it resumed)."""
        evaluated = any(h.get("step") == self.step for h in self.history)
        return (
            self.config.keep_checkpoints
            and evaluated
            and not self.checkpoint_path(f"update_{self.step}").is_file()
        )

    def evaluation_missing(self) -> bool:
        """Whether this step is an evaluation point with no result yet (a run stopped while evaluating)."""
        cfg = self.config
        due = self.step > 0 and (self.step % cfg.eval_every == 0 or self.step == cfg.steps)
        return due and self.can_act and not any(h.get("step") == self.step for h in self.history)

    @contextmanager
    def stop_signals(self):
        """SIGTERM (a cluster's time limit, a kill) and SIGINT (Ctrl-C) stop the run after the update in
        progress, so that the checkpoint saved then resumes exactly; during an evaluation they stop it at
        once (it is redone on resume). A SIGINT the process was started ignoring (a background job) stays
        ignored. Only the main thread can take signals; elsewhere nothing changes."""
        self._stop_signal, self._in_update = None, False

        def stop(signum, frame):
            self._stop_signal = signum
            if not self._in_update:
                raise KeyboardInterrupt(signal_name(signum))

        with handle_stop_signals(stop):
            yield

    @property
    def can_act(self) -> bool:
        """False for an EC-SGIQL run that trains only the diffuser (``sgiql.train_agent=false``)."""
        return self.config.agent != "ec-sgiql" or self.config.sgiql.train_agent
