"""``hecrl-eval``: evaluate a hecrl-train checkpoint in its env (``hecrl_agents.evaluate``).

    hecrl-eval --checkpoint RUN/checkpoints/best.pt [--eval.episodes 100] [--variant ec-iql]
    hecrl-eval --checkpoint RUN/checkpoints/best.pt --sgiql.num-samples 64     EC-SGIQL test-time keys
    hecrl-eval --checkpoint RUN/checkpoints/best.pt --iql.num-subgoals 16      HIQL's subgoal schedule
    hecrl-eval --checkpoint RUN/checkpoints/best.pt --factoredness 400         the paper's Table 4
    hecrl-eval --checkpoint RUN/checkpoints/best.pt --sweep 1 2 3 4 5 6        other object counts

The eval.*, sgiql.* and iql.* defaults are the checkpoint's own (``--checkpoint FILE --help`` shows them),
with --variant applied; only the flags given change them.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

import torch

from hecrl_agents.cli.common import fail
from hecrl_agents.config import ConfigError, EvalConfig, config_from_dict
from hecrl_agents.ec_agents import ECIQL, ECSGIQL, SGIQLConfig, combine
from hecrl_agents.evaluate import VARIANTS, apply_overrides, evaluate
from hecrl_agents.iql import TEST_TIME_IQL, IQLConfig
from hecrl_agents.malloc import tune_malloc
from hecrl_agents.train import TEST_TIME_SGIQL, load_agent
from hecrl_data.cli.command import as_instance, only_keys, parse

Variant = Literal["ours", "max-value", "random-sample", "ec-iql"]
TestTimeSGIQL = only_keys(SGIQLConfig, TEST_TIME_SGIQL)
TestTimeIQL = only_keys(IQLConfig, TEST_TIME_IQL)


@dataclass
class EvalCommand:
    """Evaluate a checkpoint written by hecrl-train in its env (defaults of eval.* and sgiql.*: the
    checkpoint's)."""

    checkpoint: str
    """A latest.pt or best.pt written by hecrl-train."""
    out: str | None = None
    """Where metrics.json and the videos go; None: RUN/eval/<checkpoint name> beside the checkpoint."""
    device: str = "cpu"
    """cpu or cuda."""
    subgoal_checkpoint: str | None = None
    """EC-SGIQL from two runs: the low level of --checkpoint (EC-IQL or EC-SGIQL) and the subgoal model of
    this EC-SGIQL checkpoint."""
    variant: Variant | None = None
    """EC-SGIQL test-time ablation: ours, max-value, random-sample, or ec-iql (no subgoals)."""
    factoredness: int | None = None
    """Instead of episodes: modified entities per first subgoal over this many random (start, goal) pairs."""
    sweep: tuple[int, ...] = ()
    """Object counts to evaluate the same weights on (PPP-Cube), e.g. --sweep 1 2 3 4 5 6."""
    encoder: str | None = None
    """Image agents: the encoder checkpoint, if it moved since the latent dataset was encoded."""
    eval: EvalConfig = field(default_factory=EvalConfig)
    """Evaluation settings (defaults: the checkpoint's)."""
    sgiql: TestTimeSGIQL = field(default_factory=TestTimeSGIQL)
    """EC-SGIQL test-time subgoal selection (defaults: the checkpoint's, then --variant's)."""
    iql: TestTimeIQL = field(default_factory=TestTimeIQL)
    """HIQL's test-time subgoal schedule (defaults: the checkpoint's; num_subgoals None: from the episode
    limit)."""


def load(checkpoint: str, device: str, subgoal_checkpoint: str | None, variant: str | None):
    """The agent to evaluate (two checkpoints combined, a variant applied) and its checkpoint dict."""
    agent, saved = load_agent(checkpoint, device)
    if subgoal_checkpoint:
        source, _ = load_agent(subgoal_checkpoint, device)
        if not isinstance(agent, ECIQL) or not isinstance(source, ECSGIQL):
            raise ConfigError(
                "--subgoal-checkpoint combines an EC-IQL/EC-SGIQL --checkpoint with an EC-SGIQL subgoal run; "
                f"got {type(agent).__name__} and {type(source).__name__}"
            )
        agent = combine(agent, source)
    elif isinstance(agent, ECSGIQL) and not agent.sgiql.train_agent:
        raise ConfigError(
            f"{checkpoint} holds only a trained diffuser (--sgiql.no-train-agent); evaluate it as "
            "--checkpoint LOW_LEVEL.pt --subgoal-checkpoint THIS.pt"
        )
    if variant:
        if not hasattr(agent, "sgiql"):
            raise ConfigError(
                f"--variant needs an EC-SGIQL agent; the checkpoint holds {type(agent).__name__}"
            )
        if agent.sgiql.generator == "awr" and variant in ("max-value", "random-sample"):
            raise ConfigError(f"--variant {variant} selects among diffusion samples; this is an AWR agent")
        for key, value in VARIANTS[variant].items():
            setattr(agent.sgiql, key, value)
    return agent, saved


def parse_eval(argv: list[str] | None = None):
    """(EvalCommand, the loaded agent, its checkpoint dict, the command's defaults)."""
    loaded: dict = {}

    def defaults(values: dict) -> EvalCommand | None:
        if values["--checkpoint"] is None:
            return None  # --help without a checkpoint: the generic defaults; tyro asks for --checkpoint
        variant = values["--variant"] if values["--variant"] in VARIANTS else None  # others: tyro refuses
        device = values["--device"] or "cpu"
        agent, saved = load(values["--checkpoint"], device, values["--subgoal-checkpoint"], variant)
        sgiql = getattr(agent, "sgiql", None)
        loaded["default"] = EvalCommand(
            checkpoint=values["--checkpoint"],
            device=device,
            subgoal_checkpoint=values["--subgoal-checkpoint"],
            variant=variant,
            eval=config_from_dict(saved["config"]).eval,
            sgiql=TestTimeSGIQL() if sgiql is None else as_instance(TestTimeSGIQL, sgiql),
            iql=as_instance(TestTimeIQL, agent.config)
            if isinstance(getattr(agent, "config", None), IQLConfig)
            else TestTimeIQL(),
        )
        loaded.update(agent=agent, saved=saved)
        return loaded["default"]

    command = parse(
        EvalCommand,
        argv,
        prog="hecrl-eval",
        description=__doc__.split("\n\n", 1)[1].rstrip(),
        prescan_flags=("--checkpoint", "--device", "--subgoal-checkpoint", "--variant"),
        defaults=defaults,
        show=_show,
    )
    return command, loaded["agent"], loaded["saved"], loaded["default"]


def _show(command: EvalCommand) -> dict:
    shown = asdict(command)
    shown["sgiql"] = {key: shown["sgiql"][key] for key in TEST_TIME_SGIQL}
    shown["iql"] = {key: shown["iql"][key] for key in TEST_TIME_IQL}
    return shown


def run(command: EvalCommand, agent, saved: dict, defaults: EvalCommand) -> tuple[dict, Path]:
    """Evaluate as ``command`` says; the report and the file it was written to."""
    changed = {
        f"sgiql.{key}": getattr(command.sgiql, key)
        for key in TEST_TIME_SGIQL
        if getattr(command.sgiql, key) != getattr(defaults.sgiql, key)
    }
    changed.update(
        {
            f"iql.{key}": getattr(command.iql, key)
            for key in TEST_TIME_IQL
            if getattr(command.iql, key) != getattr(defaults.iql, key)
        }
    )
    config = command.eval
    apply_overrides(agent, config, changed)  # the sgiql / iql keys the flags changed, checked
    if saved.get("encoder") and (command.sweep or command.factoredness is not None):
        raise ConfigError(
            "--sweep and --factoredness work on state checkpoints only; this agent was trained on "
            "encoded images (evaluate it with plain hecrl-eval --checkpoint ...)"
        )
    env_id = config.env_id or saved["env_id"]
    checkpoint = Path(command.checkpoint)
    out = Path(command.out) if command.out else checkpoint.parent.parent / "eval" / checkpoint.stem
    report = {"env_id": env_id, "eval": asdict(config)}
    if hasattr(agent, "sgiql"):
        report["sgiql"] = asdict(agent.sgiql)
    elif hasattr(agent, "goal_actor"):
        report["iql"] = {key: getattr(agent.config, key) for key in TEST_TIME_IQL}
    with torch.no_grad():
        if command.factoredness is not None:
            from hecrl_agents.generalisation import factoredness

            report["factoredness"] = factoredness(agent, env_id, saved["env_kwargs"], command.factoredness)
            out.mkdir(parents=True, exist_ok=True)
            written = out / "factoredness.json"
            written.write_text(json.dumps(report, indent=2))
        elif command.sweep:
            from hecrl_agents.generalisation import generalisation_sweep

            counts = list(command.sweep)
            report["sweep"] = generalisation_sweep(agent, env_id, saved["env_kwargs"], counts, config, out)
            written = out / "sweep.json"
        else:
            report["metrics"] = evaluate(
                agent,
                env_id,
                saved["env_kwargs"],
                config,
                out,
                encoder=saved.get("encoder"),
                encoder_checkpoint=command.encoder,
            )
            written = out / "metrics.json"
    return report, written


def main(argv: list[str] | None = None) -> None:
    try:
        command, agent, saved, defaults = parse_eval(argv)
        tune_malloc()  # reuse freed activation memory: faster on CPU (see hecrl_agents.malloc)
        report, written = run(command, agent, saved, defaults)
    except (ConfigError, FileNotFoundError, RuntimeError, ValueError) as error:
        fail(error)
    print(json.dumps(report, indent=2))
    print(f"wrote {written}")


if __name__ == "__main__":
    main()
