"""hecrl-data: collection, the on-disk format, crash safety, resume, determinism, Minari conversion."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hecrl_data.collect import CollectConfig, collect
from hecrl_data.dataset import Dataset
from hecrl_data.episode_file import DatasetError

ENV = "HECRL/PPP-Cube-1-v0"


def small_config(out, **overrides):
    settings = dict(env=ENV, episodes=6, out=out, episode_length=25, seed=3, val_fraction=0.34)
    settings.update(overrides)
    return CollectConfig(**settings)


def assert_same_arrays(a: Dataset, b: Dataset):
    for split in ("train", "val"):
        assert a.episodes(split) == b.episodes(split)
        for index in a.episodes(split):
            x, y = a.episode(index, split), b.episode(index, split)
            assert x.keys() == y.keys()
            for key in x:
                assert x[key].dtype == y[key].dtype and np.array_equal(x[key], y[key]), (split, index, key)


@pytest.fixture(scope="module")
def state_dataset(tmp_path_factory):
    return collect(small_config(tmp_path_factory.mktemp("data") / "state", workers=2))


def test_round_trip_and_metadata(state_dataset):
    ds = state_dataset
    meta = ds.metadata
    assert meta["env_id"] == f"hecrl_envs:{ENV}"
    assert meta["env_kwargs"] == {"obs_type": "state"}
    assert meta["collector"]["name"] == "PickPlacePushCollector"
    assert meta["collector"]["settings"]["p_random_action"] == 0.1
    assert meta["seed"] == 3 and meta["episode_length"] == 25
    assert meta["episodes"] == {"train": 6, "val": 2}
    assert meta["transitions"] == {"train": 150, "val": 50}
    assert {"hecrl-data", "gymnasium", "numpy"} <= set(meta["versions"])
    assert ds.episodes("train") == list(range(6)) and ds.episodes("val") == [0, 1]
    ep = ds.episode(0)
    assert ep["observations/observation"].shape == (26, 2, 13)
    assert ep["observations/observation"].dtype == np.float32
    assert ep["actions"].shape == (25, 5) and ep["rewards"].shape == (25,)
    assert ep["truncations"][-1] and not ep["terminations"].any()
    for key, spec in meta["keys"].items():
        assert list(ep[key].shape[1:]) == spec["shape"] and ep[key].dtype.str == spec["dtype"], key
    # The data are what the env did: replaying the actions from the episode's seed gives the same states.
    from hecrl_data.collect import episode_seeds

    env = ds.make_env()
    obs, _ = env.reset(seed=episode_seeds(3, "train", 0)[0])
    np.testing.assert_array_equal(obs["observation"], ep["observations/observation"][0])
    for t in range(25):
        obs, *_ = env.step(ep["actions"][t])
        np.testing.assert_array_equal(obs["observation"], ep["observations/observation"][t + 1])
    assert ds.validate() == []


def test_pixel_round_trip(tmp_path):
    ds = collect(
        small_config(tmp_path / "pix", episodes=2, episode_length=8, obs_type="pixels", val_fraction=0)
    )
    ep = ds.episode(1)
    assert ep["observations/observation"].shape == (9, 2, 128, 128, 3)
    assert ep["observations/observation"].dtype == np.uint8
    with ds.open_episode(1) as f:
        np.testing.assert_array_equal(
            f.read("observations/observation", 3, 7), ep["observations/observation"][3:7]
        )
    summary = ds.summary()
    assert summary["bytes_per_transition"] > 1000 and summary["episodes_present"] == {"train": 2, "val": 0}


def test_determinism_whatever_the_worker_count(state_dataset, tmp_path):
    assert_same_arrays(state_dataset, collect(small_config(tmp_path / "one_worker", workers=1)))


def test_minari_round_trip(state_dataset, tmp_path, monkeypatch):
    pytest.importorskip("minari")
    import minari

    from hecrl_data.minari_io import from_minari, to_minari

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    to_minari(state_dataset, "hecrl/test-ppp-v0")
    loaded = minari.load_dataset("hecrl/test-ppp-v0")
    assert loaded.total_episodes == 6 and loaded.total_steps == 150
    first = next(loaded.iterate_episodes())
    np.testing.assert_array_equal(
        first.observations["observation"], state_dataset.episode(0)["observations/observation"]
    )
    back = from_minari("hecrl/test-ppp-v0", tmp_path / "back")
    for index in state_dataset.episodes("train"):
        x, y = state_dataset.episode(index), back.episode(index)
        assert x.keys() == y.keys()
        for key in x:
            assert x[key].dtype == y[key].dtype and np.array_equal(x[key], y[key]), key


def test_sigkill_then_resume_equals_uninterrupted(tmp_path):
    out = tmp_path / "killed"
    args = ["--env", ENV, "--episodes", "10", "--out", str(out), "--episode-length", "40", "--seed", "7"]
    rng = np.random.default_rng(0)
    kills = 0
    for attempt in range(3):
        command = [sys.executable, "-m", "hecrl_data.cli.collect", *args] + (["--resume"] if attempt else [])
        proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        before = len(list((out / "episodes").glob("*.zip"))) if (out / "episodes").exists() else 0
        deadline = time.time() + 120
        while time.time() < deadline and proc.poll() is None:
            if (out / "episodes").exists() and len(list((out / "episodes").glob("*.zip"))) > before:
                break
            time.sleep(0.01)
        time.sleep(rng.uniform(0.0, 0.3))
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            kills += 1
        proc.wait()
        ds = Dataset(out)
        assert ds.validate() == []  # every episode present is whole
        for split in ("train", "val"):
            for index in ds.episodes(split):
                ds.episode(index, split)
    assert kills >= 1
    assert sum(map(len, Dataset(out).missing().values())) > 0 or kills < 3
    done = subprocess.run(
        [sys.executable, "-m", "hecrl_data.cli.collect", *args, "--resume"], capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr[-2000:]
    resumed = Dataset(out)
    assert resumed.missing() == {"train": [], "val": []}
    assert not list((out / "episodes").glob(".*.tmp"))
    reference = collect(
        CollectConfig(env=ENV, episodes=10, out=tmp_path / "clean", episode_length=40, seed=7, workers=2)
    )
    assert_same_arrays(resumed, reference)


def test_existing_dataset_needs_resume_and_same_settings(state_dataset):
    with pytest.raises(DatasetError, match="already holds a dataset; pass --resume"):
        collect(small_config(state_dataset.root))
    with pytest.raises(DatasetError, match=r"collected with seed=3, this run asks for 4"):
        collect(small_config(state_dataset.root, seed=4, resume=True))


def test_bad_inputs(tmp_path, state_dataset):
    with pytest.raises(DatasetError, match=f"dataset directory {tmp_path / 'nowhere'} does not exist"):
        Dataset(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="metadata.json is missing"):
        Dataset(tmp_path / "empty")
    with pytest.raises(ValueError, match="--episodes must be >= 1, got 0"):
        collect(small_config(tmp_path / "x", episodes=0))
    import gymnasium as gym

    with pytest.raises(gym.error.NameNotFound, match="'HECRL/No-Such-Env-v0' is not registered"):
        collect(small_config(tmp_path / "y", env="HECRL/No-Such-Env-v0"))


def copy_dataset(src: Path, dst: Path) -> Dataset:
    import shutil

    shutil.copytree(src, dst)
    return Dataset(dst)


def test_corrupted_and_truncated_chunks_are_reported_with_their_file(state_dataset, tmp_path):
    ds = copy_dataset(state_dataset.root, tmp_path / "broken")
    victim = ds.root / "episodes" / "train-000002.zip"
    raw = bytearray(victim.read_bytes())
    raw[200] ^= 0xFF  # flip a byte inside the first chunk
    victim.write_bytes(bytes(raw))
    truncated = ds.root / "episodes" / "train-000004.zip"
    truncated.write_bytes(truncated.read_bytes()[: truncated.stat().st_size // 2])
    problems = Dataset(ds.root).validate()
    assert len(problems) == 2
    assert "train-000002.zip" in problems[0] and "train-000004.zip" in problems[1]
    with pytest.raises(DatasetError, match="train-000004.zip"):
        Dataset(ds.root).episode(4)
    cli = subprocess.run(
        [sys.executable, "-m", "hecrl_data.cli.data", "validate", str(ds.root)],
        capture_output=True,
        text=True,
    )
    assert cli.returncode == 1 and "train-000002.zip" in cli.stderr


def test_unregistered_env_id_in_a_dataset(state_dataset, tmp_path):
    ds = copy_dataset(state_dataset.root, tmp_path / "alien")
    meta = json.loads((ds.root / "metadata.json").read_text())
    meta["env_id"] = "no_such_package:Alien-v0"
    (ds.root / "metadata.json").write_text(json.dumps(meta))
    import gymnasium as gym

    with pytest.raises(gym.error.NameNotFound, match="no_such_package:Alien-v0"):
        Dataset(ds.root).make_env()


def test_hecrl_data_never_imports_hecrl_envs():
    code = (
        "import sys\n"
        "import hecrl_data.cli.collect, hecrl_data.cli.data\n"
        "import hecrl_data.collect, hecrl_data.dataset, hecrl_data.envs\n"
        "import hecrl_data.minari_io, hecrl_data.pool, hecrl_data.sampler\n"
        "print('hecrl_envs' in sys.modules)\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "False"


def test_cli_help_and_kwargs(tmp_path):
    help_text = subprocess.run(
        [sys.executable, "-m", "hecrl_data.cli.collect", "--help"], capture_output=True, text=True
    )
    assert (
        help_text.returncode == 0 and "--val-fraction" in help_text.stdout and "--resume" in help_text.stdout
    )
    ds = collect(
        small_config(
            tmp_path / "kw",
            episodes=1,
            val_fraction=0.0,
            episode_length=5,
            env_kwargs={"identity": "random_slot"},
            policy_kwargs={"p_random_action": 0.5},
        )
    )
    assert ds.metadata["env_kwargs"]["identity"] == "random_slot"
    assert ds.metadata["collector"]["settings"]["p_random_action"] == 0.5
    assert ds.episode(0)["observations/observation"].shape == (6, 2, 15)


def test_resume_repairs_metadata_keys(state_dataset, tmp_path):
    ds = copy_dataset(state_dataset.root, tmp_path / "nokeys")
    meta = json.loads((ds.root / "metadata.json").read_text())
    meta["keys"] = {}  # as if killed after the first episode file but before the metadata update
    (ds.root / "metadata.json").write_text(json.dumps(meta))
    assert "lists no keys" in Dataset(ds.root).validate()[0]
    repaired = collect(small_config(ds.root, resume=True))
    assert repaired.keys() == state_dataset.keys() and repaired.validate() == []
