"""Parallel evaluation: results independent of the number of env workers, batched subgoal selection,
videos, redrawn tasks, and workers that fail or are interrupted."""

import json
import multiprocessing
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from hecrl_agents.config import EvalConfig, TrainConfig, to_dict
from hecrl_agents.diffusion import DiffuserConfig
from hecrl_agents.ec_agents import ECSGIQL, SGIQLConfig
from hecrl_agents.ec_diffuser import ECDiffuser, ECDiffuserConfig, window_stats
from hecrl_agents.eit import EITConfig
from hecrl_agents.episodes import EvaluationError
from hecrl_agents.evaluate import evaluate
from hecrl_agents.generalisation import factoredness
from hecrl_agents.iql import GCIQL, IQLConfig
from hecrl_agents.normalizer import ObsNormalizer
from hecrl_data.eval_envs import prepare_worker_process

SMALL_EIT = EITConfig(embed_dim=32, heads=4, hidden_dim=64)
SMALL_DIFFUSER = DiffuserConfig(embed_dim=32, heads=4, layers=2, hidden_dim=64)
PPP1, PPP2, SCENE = (f"hecrl_envs:HECRL/{name}" for name in ("PPP-Cube-1-v0", "PPP-Cube-2-v0", "Scene-v0"))
STATE = {"obs_type": "state"}


def identity(features: int) -> ObsNormalizer:
    return ObsNormalizer(np.zeros(features), np.ones(features) - 1e-6)


def gciql(entities: int, features: int = 13) -> GCIQL:
    return GCIQL((entities, features), 5, identity(features), IQLConfig(hidden_dim=32, num_layers=2), seed=1)


def sgiql(entities: int, **settings) -> ECSGIQL:
    config = SGIQLConfig(**{"diffuser": SMALL_DIFFUSER, "num_samples": 8, "subgoal_interval": 3, **settings})
    return ECSGIQL((entities, 13), 5, identity(13), eit=SMALL_EIT, sgiql=config, seed=1)


def episodes_of(out: Path) -> list[dict]:
    return json.loads((out / "metrics.json").read_text())["episodes"]


def child_pids(parent: int) -> set[int]:
    """Live (non-zombie) processes whose parent is ``parent``."""
    pids = set()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            state, ppid = stat.read_text().rsplit(")", 1)[1].split()[:2]
        except (OSError, IndexError):
            continue
        if int(ppid) == parent and state != "Z":
            pids.add(int(stat.parent.name))
    return pids


def alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.parametrize(
    "agent, env_id, episodes, videos",
    [(gciql(2), PPP1, 5, 0), (sgiql(3), PPP2, 4, 1), (gciql(6), SCENE, 7, 0)],
    ids=["gciql", "ec-sgiql", "scene-tasks"],
)
def test_results_do_not_depend_on_num_envs(agent, env_id, episodes, videos, tmp_path, monkeypatch):
    chosen = {}  # num_envs -> episode -> the subgoals chosen for it, in order
    if isinstance(agent, ECSGIQL):
        propose = agent.propose_subgoals

        def logged(s, g, rows=None):
            subgoals, info = propose(s, g, rows)
            for row, subgoal in zip(rows, subgoals, strict=True):
                chosen[num_envs].setdefault(int(agent._episode[row]), []).append(subgoal.numpy())
            return subgoals, info

        monkeypatch.setattr(agent, "propose_subgoals", logged)
    runs = {}
    for num_envs in (1, 3):
        chosen[num_envs] = {}
        config = EvalConfig(episodes=episodes, max_steps=10, videos=videos, num_envs=num_envs)
        metrics = evaluate(agent, env_id, STATE, config, tmp_path / str(num_envs))
        assert metrics["num_envs"] == num_envs and metrics["episodes"] == episodes
        assert metrics["episodes_per_second"] > 0 and metrics["eval_seconds"] > 0
        runs[num_envs] = episodes_of(tmp_path / str(num_envs))
    assert runs[1] == runs[3]  # every number of every episode, in episode order
    if chosen[1]:  # and the same subgoals, though episode k ran in another row of another batch size
        assert sorted(chosen[1]) == sorted(chosen[3]) == list(range(episodes))
        for k, subgoals in chosen[1].items():
            np.testing.assert_allclose(np.stack(subgoals), np.stack(chosen[3][k]), atol=1e-5)
    assert [r["episode"] for r in runs[1]] == list(range(episodes))
    assert [r["seed"] for r in runs[1]] == [10_000 + k for k in range(episodes)]
    assert all(r["steps"] == 10 for r in runs[1])  # every episode to its limit, none lost or doubled
    if env_id == SCENE:
        assert [r["task_id"] for r in runs[1]] == [1 + k % 5 for k in range(episodes)]
        assert "success_task_5" in json.loads((tmp_path / "1" / "metrics.json").read_text())["mean"]
    if isinstance(agent, ECSGIQL):
        assert all("subgoal_fallback_rate" in r for r in runs[1])
    for num_envs in (1, 3):
        videos_written = sorted(p.name for p in (tmp_path / str(num_envs)).glob("*.mp4"))
        assert videos_written == [f"episode_{k:03d}.mp4" for k in range(videos)]
    if videos:
        import imageio.v3 as iio

        frames = iio.imread(tmp_path / "3" / "episode_000.mp4")
        assert frames.shape == (11, 384, 384 + 4 + 384, 3)  # 10 steps + the final state; view | goal


def test_subgoals_are_the_same_in_a_batch_of_one_and_of_four():
    agent = sgiql(3, reachability_threshold=-1e9, num_samples=16)
    rng = np.random.default_rng(0)
    obs, goal = rng.normal(size=(2, 4, 3, 13)).astype(np.float32)
    agent.reset_episode(np.arange(4), episodes=[5, 6, 7, 8])
    agent.act(obs, goal, rows=np.arange(4))
    together, chosen = agent.current_subgoals(), agent.last_selection["index"].tolist()
    for r in range(4):
        agent.reset_episode([0], episodes=[5 + r])
        agent.act(obs[r : r + 1], goal[r : r + 1], rows=[0])
        assert agent.last_selection["index"].tolist() == [chosen[r]]
        np.testing.assert_allclose(agent.current_subgoals()[0], together[r], atol=1e-5)
    agent.reset_episode([0], episodes=[9])  # another episode: other candidates
    agent.act(obs[:1], goal[:1], rows=[0])
    assert not np.allclose(agent.current_subgoals()[0], together[0], atol=1e-3)
    with pytest.raises(ValueError, match=r"rows \[7\] were not started .*reset_episode\(rows, episodes\)"):
        agent.act(obs[:1], goal[:1], rows=[7])


def test_ec_diffuser_plans_per_episode():
    stats = window_stats(np.random.default_rng(0).normal(size=(8, 2, 3)), np.zeros((8, 2)))
    config = ECDiffuserConfig(embed_dim=32, hidden_dim=32, heads=4, layers=1, precision="float32")
    agent = ECDiffuser((2, 3), 2, stats, config)
    obs, goal = np.random.default_rng(1).normal(size=(2, 3, 2, 3)).astype(np.float32)
    agent.reset_episode(np.arange(3), episodes=[4, 5, 6])
    together = agent.act(obs, goal, rows=np.arange(3))
    agent.reset_episode([1], episodes=[6])
    np.testing.assert_allclose(agent.act(obs[2:], goal[2:], rows=[1]), together[2:], atol=1e-5)


def test_factoredness_does_not_depend_on_num_envs():
    agent = sgiql(3)
    results = [factoredness(agent, PPP2, STATE, pairs=5, num_envs=n) for n in (1, 3)]
    assert results[0] == results[1] and results[0]["pairs"] == 5


def test_redraw_solved_is_deterministic(tmp_path):
    agent = gciql(2)
    plain = EvalConfig(episodes=3, max_steps=2, videos=0, num_envs=3)
    metrics = evaluate(agent, PPP1, STATE, plain, tmp_path / "plain")
    solved = [r["solved_at_reset"] for r in episodes_of(tmp_path / "plain")]
    assert solved == [0.0, 0.0, 1.0]  # seed 10002 puts the cube on its goal
    assert metrics["solved_at_reset"] == pytest.approx(1 / 3)
    for num_envs in (1, 3):
        config = EvalConfig(episodes=3, max_steps=2, videos=0, num_envs=num_envs, redraw_solved=True)
        evaluate(agent, PPP1, STATE, config, tmp_path / f"redraw{num_envs}")
    redrawn = episodes_of(tmp_path / "redraw1")
    assert redrawn == episodes_of(tmp_path / "redraw3")
    assert [r["redraws"] for r in redrawn] == [0, 0, 1] and redrawn[2]["seed"] != 10_002
    assert redrawn[2]["solved_at_reset"] == 1.0 and redrawn[2]["success"] == 0.0


@pytest.mark.parametrize(
    "how, message", [("raise", "RuntimeError: the env broke"), ("exit", "exit code 3) died")]
)
def test_a_failing_worker_ends_the_evaluation_with_its_episode_and_no_process_left(how, message):
    before = child_pids(os.getpid())
    config = EvalConfig(episodes=4, videos=0, num_envs=3, start_method="fork")
    with pytest.raises(EvaluationError, match="episode 2") as failure:
        evaluate(gciql(2), "evalenvs:Test/Breaking-v0", {"how": how}, config)
    assert message in str(failure.value)
    if how == "raise":
        assert "step 7 (seed 10002) failed" in str(failure.value)
    assert child_pids(os.getpid()) <= before


def _checkpoint(path: Path) -> Path:
    config = TrainConfig(agent="gciql")
    config.iql.hidden_dim, config.iql.num_layers = 32, 2
    agent = gciql(2)
    checkpoint = agent.checkpoint()
    checkpoint.update(config=to_dict(config), env_id=PPP1, env_kwargs=STATE, encoder=None, step=0)
    torch.save(checkpoint, path)
    return path


def _worker_until_signalled(ready) -> None:
    prepare_worker_process()
    ready.set()
    time.sleep(60)


def test_a_sigterm_ends_a_forked_worker_quietly_not_with_its_parents_handler():
    """A trainer's SIGTERM handler raises KeyboardInterrupt; a worker forked from it must not inherit it,
    or a job stopped as a whole (a scheduler, ``kill`` of every process) prints a traceback per worker."""
    context = multiprocessing.get_context("fork")
    ready = context.Event()

    def raising(signum, frame):
        raise KeyboardInterrupt(signum)

    before = signal.signal(signal.SIGTERM, raising)
    try:
        worker = context.Process(target=_worker_until_signalled, args=(ready,))
        worker.start()
    finally:
        signal.signal(signal.SIGTERM, before)
    try:
        assert ready.wait(30), "the worker did not start"
        os.kill(worker.pid, signal.SIGTERM)
        worker.join(30)
        assert worker.exitcode == -signal.SIGTERM  # killed by the signal, not exit code 1 from a raise
    finally:
        if worker.is_alive():
            worker.kill()


@pytest.mark.parametrize("kill", [signal.SIGINT, signal.SIGKILL], ids=["ctrl-c", "kill"])
def test_interrupted_hecrl_eval_leaves_no_worker(kill, tmp_path):
    """Ctrl-C reaches the terminal's whole process group; a kill only hecrl-eval itself."""
    checkpoint = _checkpoint(tmp_path / "a.pt")
    # -X faulthandler: should it hang, SIGABRT makes it print every thread's Python stack (below)
    command = [sys.executable, "-X", "faulthandler", "-m", "hecrl_agents.cli.eval", "--checkpoint"]
    command += [str(checkpoint), "--out", str(tmp_path / "eval"), "--eval.episodes", "4"]
    command += ["--eval.max-steps", "1000000", "--eval.num-envs", "2", "--eval.videos", "0"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    # A test run started in the background by a shell (`pytest &`, nohup) inherits Ctrl-C ignored, and so
    # would hecrl-eval (rightly: a background job is not to be interrupted): start it with SIGINT handled,
    # as a terminal's foreground job has it (a handled signal is reset to the default on exec).
    inherited = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        process = subprocess.Popen(
            command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env, start_new_session=True
        )
    finally:
        signal.signal(signal.SIGINT, inherited)
    try:
        deadline = time.monotonic() + 240
        while len(workers := child_pids(process.pid)) < 2:
            assert process.poll() is None, process.stderr.read().decode()[-2000:]
            assert time.monotonic() < deadline, "hecrl-eval did not start its workers"
            time.sleep(0.2)
        time.sleep(2.0)  # into the stepping loop
        if kill == signal.SIGINT:
            os.killpg(process.pid, signal.SIGINT)
        else:
            process.send_signal(kill)
        try:
            process.wait(timeout=60)
        except subprocess.TimeoutExpired:  # show where it hangs
            process.send_signal(signal.SIGABRT)
            stacks = process.communicate(timeout=30)[1].decode(errors="replace")
            pytest.fail(f"hecrl-eval did not exit within 60 s of {kill.name}; its stacks:\n{stacks[-6000:]}")
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
    deadline = time.monotonic() + 20
    while any(alive(pid) for pid in workers) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not [pid for pid in workers if alive(pid)], "env workers outlived hecrl-eval"
