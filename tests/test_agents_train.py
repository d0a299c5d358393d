"""hecrl-train / hecrl-eval: configs and their errors, exact resume, evaluation, SB3 compatibility."""

import json
import os
import shutil
import signal
import subprocess
import sys

import numpy as np
import pytest
import torch

from hecrl_agents.config import ConfigError, build_config
from hecrl_agents.evaluate import evaluate
from hecrl_agents.train import Trainer, load_agent
from hecrl_data.collect import CollectConfig, collect

TINY = [
    "iql.hidden_dim=32",
    "iql.num_layers=2",
    "batch_size=32",
    "log_every=2",
    "eval.episodes=1",
    "eval.max_steps=6",
    "eval.videos=1",
]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("agents") / "ppp1"
    return collect(
        CollectConfig(
            env="HECRL/PPP-Cube-1-v0", episodes=4, out=out, episode_length=30, seed=0, val_fraction=0.0
        )
    )


def test_config_errors_name_the_problem():
    with pytest.raises(ConfigError, match=r"unknown config key 'iql.alpah'; did you mean 'iql.alpha'\?"):
        build_config(overrides=["iql.alpah=0.2"])
    with pytest.raises(
        ConfigError, match=r"unknown preset 'ppp-cube-state/gciq'; did you mean 'ppp-cube-state/gciql'"
    ):
        build_config(overrides=["preset=ppp-cube-state/gciq"])
    with pytest.raises(ConfigError, match=r"steps='many' is not a valid int"):
        build_config(overrides=["steps=many"])
    with pytest.raises(ConfigError, match=r"agent='sac' is not one of"):
        build_config(overrides=["agent=sac"])
    config = build_config(overrides=["preset=stack-cube-state/hiql", "iql.alpha=0.3"])
    assert config.agent == "hiql" and config.iql.alpha == 0.3 and config.steps == 3_001_000
    if not torch.cuda.is_available():
        from hecrl_agents.train import resolve_device

        with pytest.raises(ConfigError, match=r"device='cuda' but CUDA is not available"):
            resolve_device("cuda")


def test_train_cli_errors(capsys):
    """In process (hecrl-train's main with an argv): each error exits 2 and names the problem."""
    from hecrl_agents.cli.train import main

    def fails(*argv) -> str:
        with pytest.raises(SystemExit) as exit_info:
            main(list(argv))
        assert exit_info.value.code == 2
        return capsys.readouterr().err

    unknown = fails("--dataset", "x", "--iql.alpah", "1")
    assert "--iql.alpah" in unknown and "--iql.alpha" in unknown
    assert "/nonexistent/data does not exist" in fails("--dataset", "/nonexistent/data")
    if not torch.cuda.is_available():
        assert "CUDA is not available" in fails("--dataset", "x", "--device", "cuda")


def test_config_file(tmp_path):
    path = tmp_path / "run.toml"
    path.write_text('agent = "hiql"\nsteps = 7\n[iql]\nalpha = 0.25\n')
    config = build_config(str(path), ["steps=9"])
    assert (config.agent, config.steps, config.iql.alpha) == ("hiql", 9, 0.25)


def train(dataset, out, steps, agent="gciql", extra=()):
    config = build_config(
        overrides=[
            f"dataset={dataset.root}",
            f"out={out}",
            f"steps={steps}",
            f"agent={agent}",
            f"eval_every={steps}",
            *TINY,
            *extra,
        ]
    )
    trainer = Trainer(config)
    trainer.run()
    return trainer


EC_TINY = [
    "eit.embed_dim=32",
    "eit.heads=4",
    "eit.hidden_dim=64",
    "sgiql.diffuser.layers=2",
    "sgiql.diffuser.embed_dim=32",
    "sgiql.diffuser.heads=4",
    "sgiql.diffuser.hidden_dim=64",
    "sgiql.num_samples=4",
    "sgiql.subgoal_interval=2",
    "ecd.embed_dim=32",
    "ecd.hidden_dim=32",
    "ecd.heads=4",
    "ecd.layers=1",
]


@pytest.mark.parametrize("agent", ["gciql", "hiql", "ec-iql", "ec-sgiql", "ec-diffuser"])
def test_resume_equals_uninterrupted(dataset, tmp_path, agent):
    """Also across storages: the uninterrupted run samples from the memmap cache, the interrupted one
    starts in RAM and resumes memory-mapped (same statistics, same batches)."""
    extra = EC_TINY if agent.startswith("ec-") else ()
    straight = train(dataset, tmp_path / "a", 6, agent, [*extra, "data.storage=memmap"])
    train(dataset, tmp_path / "b", 3, agent, [*extra, "data.storage=ram"])
    resumed = train(dataset, tmp_path / "b", 6, agent, [*extra, "data.storage=memmap"])
    assert (straight.sampler.store.storage, resumed.sampler.store.storage) == ("memmap", "memmap")
    assert resumed.step == 6
    for p, q in zip(straight.agent.parameters(), resumed.agent.parameters(), strict=True):
        assert torch.equal(p, q)
    assert straight.sampler.rng.bit_generator.state == resumed.sampler.rng.bit_generator.state
    run = tmp_path / "b"
    assert (run / "checkpoints" / "latest.pt").is_file() and (run / "checkpoints" / "best.pt").is_file()
    metrics = json.loads((run / "eval" / "step_6" / "metrics.json").read_text())
    assert set(metrics["mean"]) >= {"success", "success_fraction", "return", "interaction_rate"}
    assert (run / "eval" / "step_6" / "episode_000.mp4").stat().st_size > 1000
    assert list((run / "tensorboard").iterdir())


def test_videos_at_last_records_only_the_final_evaluation(dataset, tmp_path):
    train(dataset, tmp_path / "v", 4, extra=["eval_every=2", "videos_at=last"])
    assert not list((tmp_path / "v" / "eval" / "step_2").glob("*.mp4"))
    assert (tmp_path / "v" / "eval" / "step_4" / "episode_000.mp4").stat().st_size > 1000


def test_a_sigterm_saves_the_update_it_stopped_after_and_the_run_resumes_exactly(dataset, tmp_path):
    straight = train(dataset, tmp_path / "a", 6)
    config = build_config(
        overrides=[f"dataset={dataset.root}", f"out={tmp_path / 'b'}", "steps=6", "eval_every=6", *TINY]
    )
    stopped = Trainer(config)
    update = stopped.agent.update

    def update_then_get_a_sigterm(batch):
        result = update(batch)
        if stopped.step == 3:  # the 4th update: the signal arrives while it runs
            os.kill(os.getpid(), signal.SIGTERM)
        return result

    stopped.agent.update = update_then_get_a_sigterm
    with pytest.raises(KeyboardInterrupt, match="SIGTERM"):
        stopped.run()
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # the handler is gone after the run
    assert torch.load(tmp_path / "b" / "checkpoints" / "latest.pt", weights_only=False)["step"] == 4
    resumed = train(dataset, tmp_path / "b", 6)
    for p, q in zip(straight.agent.parameters(), resumed.agent.parameters(), strict=True):
        assert torch.equal(p, q)
    assert [h["step"] for h in resumed.history] == [6]


def test_a_run_stopped_while_evaluating_evaluates_first_when_resumed(dataset, tmp_path, monkeypatch):
    import hecrl_agents.train as train_module

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    with monkeypatch.context() as patch:
        patch.setattr(train_module, "evaluate", interrupted)
        with pytest.raises(KeyboardInterrupt):
            train(dataset, tmp_path / "e", 3)
    assert torch.load(tmp_path / "e" / "checkpoints" / "latest.pt", weights_only=False)["step"] == 3
    resumed = train(dataset, tmp_path / "e", 3)
    assert [h["step"] for h in resumed.history] == [3]


def load_reevaluate():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).parents[1] / "experiments" / "diagnostics" / "reevaluate.py"
    spec = importlib.util.spec_from_file_location("reevaluate", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_keep_checkpoints_keeps_every_evaluation_and_the_reevaluation_script_reads_them(
    dataset, tmp_path, capsys
):
    """keep_checkpoints: update_<N>.pt of each evaluation, loadable as the agent at that step; switched
    on when a run resumes, the step it resumes at is kept too (latest.pt is that step's state).
    experiments/diagnostics/reevaluate.py evaluates them on more tasks and resumes from its CSV."""
    import csv

    run = tmp_path / "k"
    train(dataset, run, 2, extra=["eval_every=2"])
    assert not list((run / "checkpoints").glob("update_*.pt"))
    trainer = train(dataset, run, 4, extra=["eval_every=2", "keep_checkpoints=true"])
    kept = sorted(p.name for p in (run / "checkpoints").glob("update_*.pt"))
    assert kept == ["update_2.pt", "update_4.pt"]
    assert not list((run / "checkpoints").glob("*.tmp"))
    train(dataset, run, 6, extra=["eval_every=2", "keep_checkpoints=true"])
    agent, saved = load_agent(run / "checkpoints" / "update_4.pt")
    assert saved["step"] == 4 and [h["step"] for h in saved["history"]] == [2, 4]
    obs = dataset.episode(0)["observations/observation"][:3]
    np.testing.assert_array_equal(agent.act(obs, obs[::-1]), trainer.agent.act(obs, obs[::-1]))

    module = load_reevaluate()
    out, png = tmp_path / "re.csv", tmp_path / "re.png"
    module.main([str(run), "--episodes", "2", "--out", str(out), "--steps", "4", "--plot", str(png)])
    module.main([str(run), "--episodes", "2", "--out", str(out)])  # step 4 is in the CSV: only 2 and 6
    rows = list(csv.DictReader(out.open()))
    assert [int(r["step"]) for r in rows] == [4, 2, 6] and png.stat().st_size > 1000
    for row in rows:  # the run's own evaluation: episode 0 (TINY), the first of the two here
        own = json.loads((run / "eval" / f"step_{row['step']}" / "metrics.json").read_text())["episodes"]
        assert float(row["success_own"]) == own[0]["success"] == float(row["success_curve"])
    assert "1 already in" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="this is .* on 3: write to another --out"):
        module.main([str(run), "--episodes", "3", "--out", str(out)])
    with pytest.raises(SystemExit, match=r"no kept checkpoint at step\(s\) \[3\]"):
        module.main([str(run), "--out", str(out), "--steps", "3"])
    with pytest.raises(SystemExit, match="expected comma-separated update counts"):
        module.main([str(run), "--out", str(out), "--steps", "20,000x"])
    with pytest.raises(SystemExit, match="not a run directory"):
        module.main([str(tmp_path / "nothing"), "--out", str(out)])
    (tmp_path / "bare" / "checkpoints").mkdir(parents=True)
    with pytest.raises(SystemExit, match="keep_checkpoints = true"):
        module.main([str(tmp_path / "bare"), "--out", str(out)])


def test_the_reevaluation_splits_the_curve_tasks_from_the_rest(tmp_path, monkeypatch):
    """success_own: the first eval.episodes episodes (the curve's tasks), success_rest the others; blank
    when fewer tasks than the curve's are evaluated."""
    module = load_reevaluate()
    saved = {"config": {"eval": {"episodes": 2}}, "step": 10, "history": [{"step": 10, "success": 0.5}]}
    in_episode_order = [1.0, 0.0, 0.0, 0.0, 1.0]
    means = {"success": 0.4, "success_fraction": 0.4, "interaction_rate": 0.1, "solved_at_reset": 0.0}

    def fake(path, episodes, device):
        return {**means, "eval_seconds": 1.0}, in_episode_order[:episodes], saved

    monkeypatch.setattr(module, "successes", fake)
    row = module.evaluate_checkpoint(tmp_path, "run", 5, "cpu")
    assert (row["success_own"], row["success_rest"], row["success_curve"]) == (0.5, pytest.approx(1 / 3), 0.5)
    assert module.evaluate_checkpoint(tmp_path, "run", 1, "cpu")["success_own"] == ""


def test_checkpoint_loads_with_identical_actions(dataset, tmp_path):
    trainer = train(dataset, tmp_path / "c", 3)
    agent, checkpoint = load_agent(tmp_path / "c" / "checkpoints" / "latest.pt")
    assert checkpoint["env_id"] == "hecrl_envs:HECRL/PPP-Cube-1-v0" and checkpoint["step"] == 3
    obs = dataset.episode(0)["observations/observation"][:5]
    np.testing.assert_array_equal(agent.act(obs, obs[::-1]), trainer.agent.act(obs, obs[::-1]))
    with pytest.raises(ConfigError, match=r"different settings \(saved -> now: agent: 'gciql' -> 'hiql'\)"):
        train(dataset, tmp_path / "c", 4, agent="hiql")


def test_a_run_saved_before_a_setting_existed_resumes_with_its_default(dataset, tmp_path):
    """A switch added after a run started (its default: the behaviour before it existed) must not strand
    the run's checkpoints: the saved config is read back with this version's defaults."""
    train(dataset, tmp_path / "old", 3)
    path = tmp_path / "old" / "checkpoints" / "latest.pt"
    checkpoint = torch.load(path, weights_only=False)
    del checkpoint["config"]["eit"]["critic_action"]  # as saved before the field was added
    torch.save(checkpoint, path)
    resumed = train(dataset, tmp_path / "old", 4)
    assert resumed.step == 4 and [h["step"] for h in resumed.history] == [3, 4]


def test_a_run_directory_moved_elsewhere_resumes(dataset, tmp_path):
    """A run copied to another path (another machine's runs/, or an experiment that reuses it) is the same
    run: its saved ``out`` must not refuse the resume."""
    train(dataset, tmp_path / "here", 3)
    shutil.copytree(tmp_path / "here", tmp_path / "there")
    resumed = train(dataset, tmp_path / "there", 4)
    assert resumed.step == 4 and [h["step"] for h in resumed.history] == [3, 4]


def test_eval_on_an_env_with_another_observation_shape_fails_clearly(dataset, tmp_path):
    trainer = train(dataset, tmp_path / "d", 2)
    from hecrl_agents.config import EvalConfig

    with pytest.raises(
        ValueError, match=r"observations of shape \(3, 13\); this agent was built for \(2, 13\)"
    ):
        evaluate(
            trainer.agent, "hecrl_envs:HECRL/PPP-Cube-2-v0", {"obs_type": "state"}, EvalConfig(episodes=1)
        )


def test_hecrl_eval_cli(dataset, tmp_path, capsys):
    """As a process once (the entry point's own start); its argument errors in process (no torch import
    to wait for)."""
    from hecrl_agents.cli.eval import main as eval_main

    train(dataset, tmp_path / "e", 2)
    checkpoint = str(tmp_path / "e/checkpoints/latest.pt")
    command = [sys.executable, "-m", "hecrl_agents.cli.eval", "--checkpoint", checkpoint]
    command += ["--eval.episodes", "2", "--eval.max-steps", "5", "--eval.videos", "0"]
    result = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    assert json.loads((tmp_path / "e/eval/latest/metrics.json").read_text())["mean"]["episodes"] == 2
    with pytest.raises(SystemExit) as bad:
        eval_main(["--checkpoint", checkpoint, "--eval.episode", "2"])
    assert bad.value.code == 2 and "--eval.episodes" in capsys.readouterr().err


def test_stable_baselines3_evaluate_policy(dataset, tmp_path):
    sb3 = pytest.importorskip("stable_baselines3")
    import gymnasium as gym
    from stable_baselines3.common.evaluation import evaluate_policy

    trainer = train(dataset, tmp_path / "f", 2)
    env = gym.make("hecrl_envs:HECRL/PPP-Cube-1-v0", max_episode_steps=5)
    mean_reward, _ = evaluate_policy(trainer.agent, env, n_eval_episodes=2, warn=False)
    assert -5.0 <= mean_reward <= 0.0
    assert sb3.__version__


EVAL_TINY = ["--eval.episodes", "1", "--eval.max-steps", "3"]


def test_hecrl_eval_subgoal_options(dataset, tmp_path, capsys):
    from hecrl_agents.cli.eval import main as eval_main

    train(dataset, tmp_path / "g", 2, "ec-sgiql", EC_TINY)
    checkpoint = str(tmp_path / "g/checkpoints/latest.pt")
    eval_main(["--checkpoint", checkpoint, "--factoredness", "3", "--sgiql.num-samples", "2"])
    report = json.loads((tmp_path / "g/eval/latest/factoredness.json").read_text())
    assert report["factoredness"]["pairs"] == 3 and 0 <= report["factoredness"]["modified_entities"] <= 1
    assert report["sgiql"]["num_samples"] == 2
    eval_main(["--checkpoint", checkpoint, "--sweep", "1", "2", *EVAL_TINY, "--eval.videos", "0"])
    sweep = json.loads((tmp_path / "g/eval/latest/sweep.json").read_text())
    assert sweep["2"]["env_id"] == "hecrl_envs:HECRL/PPP-Cube-2-v0" and sweep["2"]["num_subgoals"] == 28
    eval_main(["--checkpoint", checkpoint, "--variant", "ec-iql", *EVAL_TINY, "--eval.videos", "1"])
    assert (tmp_path / "g/eval/latest/episode_000.mp4").stat().st_size > 1000
    without = json.loads((tmp_path / "g/eval/latest/metrics.json").read_text())["mean"]
    assert without["num_subgoals"] == 0  # the subgoals off: none recorded as used
    for bad, message in [
        (["--sgiql.num-samples", "0"], "num_samples must be >= 1, got 0"),
        (["--sgiql.subgoal-interval", "0"], "subgoal_interval must be >= 1, got 0"),
        (["--sgiql.num-sample", "3"], "--sgiql.num-samples"),
        (["--sgiql.diffuser.layers", "3"], "--sgiql.diffuser.layers"),  # a training key: not offered
    ]:
        with pytest.raises(SystemExit):
            eval_main(["--checkpoint", checkpoint, *bad])
        assert message in capsys.readouterr().err


def test_modified_entities_matches_by_identity():
    from hecrl_agents.generalisation import modified_entities

    obs = np.zeros((4, 13), np.float32)
    obs[np.arange(4), 6 + np.array([0, 3, 1, 5])] = 1.0  # agent, then cubes with colour slots 3, 1, 5
    obs[1:, :3] = [[1, 0, 0.2], [0, 1, 0.2], [-1, 0, 0.2]]
    subgoal = obs[[0, 3, 1, 2]].copy()  # the same entities in another order: nothing moves
    assert modified_entities(subgoal, obs) == 0
    subgoal[1, 0] += 0.05  # the cube of slot 5 moves 5 mm; the agent moving does not count
    subgoal[0, :3] += 1.0
    assert modified_entities(subgoal, obs) == 1
    assert modified_entities(subgoal, obs, count_agent=True) == 2
    subgoal[2, 1] += 0.03  # below the 0.04 threshold
    assert modified_entities(subgoal, obs) == 1


@pytest.fixture(scope="module")
def dataset_with_val(tmp_path_factory):
    out = tmp_path_factory.mktemp("agents") / "ppp1-val"
    return collect(
        CollectConfig(
            env="HECRL/PPP-Cube-1-v0", episodes=4, out=out, episode_length=30, seed=0, val_fraction=0.5
        )
    )


@pytest.mark.parametrize("agent", ["gciql", "hiql", "ec-diffuser"])
def test_evaluations_carry_the_offline_probes(dataset_with_val, tmp_path, agent):
    """probe_* numbers beside the success at every evaluation (issue 17): all of them for the agents with
    a goal-conditioned critic, the value ones for HIQL, none for EC-Diffuser (no value function)."""
    extra = EC_TINY if agent.startswith("ec-") else ()
    row = train(dataset_with_val, tmp_path / agent, 2, agent, extra).history[-1]
    probes = {k for k in row if k.startswith("probe_")}
    if agent == "gciql":
        assert probes >= {
            "probe_value_rank",
            "probe_bc_mse",
            "probe_q_action_grad",
            "probe_q_data_minus_random",
        }
    elif agent == "hiql":
        assert probes == {"probe_value_rank", "probe_value_rank_far", "probe_value_mean"}
    else:
        assert probes == set()
    assert all(np.isfinite(row[k]) or k.startswith("probe_value_rank") for k in probes)
    off = train(dataset_with_val, tmp_path / f"{agent}-off", 2, agent, [*extra, "probes=false"]).history[-1]
    assert not any(k.startswith("probe_") for k in off)
