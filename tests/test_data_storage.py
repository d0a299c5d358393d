"""Streamed statistics, the memmap cache and the storage-independent samplers (hecrl_data.storage)."""

import errno
import os
import zlib
from pathlib import Path

import numpy as np
import pytest

import hecrl_data.cache as cache
import hecrl_data.storage as storage
from hecrl_agents.config import ConfigError, build_config
from hecrl_agents.normalizer import ObsNormalizer
from hecrl_data.collect import CollectConfig, collect
from hecrl_data.dataset import Dataset, episode_path, write_dataset
from hecrl_data.episode_file import DatasetError
from hecrl_data.sampler import GoalConditionedSampler, GoalDistribution, SamplerConfig
from hecrl_data.stats import FeatureStats, dataset_stats, merged
from hecrl_data.storage import open_store
from hecrl_data.windows import WindowSampler

OBS = "observations/observation"
ACHIEVED = "observations/achieved_goal"
SAMPLED = ["actions", ACHIEVED, OBS]


@pytest.fixture(scope="module")
def state(tmp_path_factory):
    out = tmp_path_factory.mktemp("storage") / "ppp2"
    return collect(CollectConfig(env="HECRL/PPP-Cube-2-v0", episodes=6, out=out, episode_length=40, seed=4))


def write_latents(root, lengths, seed=0, dtype=np.float16):
    """A latent-like dataset: (T + 1, 6, 5) frames of ``dtype``, (T, 3) actions, (T + 1, 2) achieved goals."""
    rng = np.random.default_rng(seed)
    episodes = (
        {
            OBS: (rng.normal(size=(T + 1, 6, 5)) * 3 + 10).astype(dtype),
            ACHIEVED: rng.uniform(size=(T + 1, 2)),
            "actions": rng.uniform(-1, 1, (T, 3)).astype(np.float32),
        }
        for T in lengths
    )
    return write_dataset(root, episodes, {"env_id": "synthetic"})


def near(achieved, goal, info):
    """A reward for the synthetic datasets (no env to ask)."""
    return -(np.linalg.norm(achieved - goal, axis=-1) > 0.3).astype(np.float32)


@pytest.fixture
def latents(tmp_path):
    return write_latents(tmp_path / "latents", [9, 14, 5, 11])


# ----- statistics -----
def test_streamed_statistics_equal_the_full_computation(state):
    frames, _ = state.load([OBS])
    full = frames[OBS].astype(np.float64).reshape(-1, frames[OBS].shape[-1])
    ram = open_store(state, SAMPLED, storage="ram")
    mapped = open_store(state, SAMPLED, storage="memmap")
    streamed = dataset_stats(state, OBS)
    for stats in (ram.stats(OBS), mapped.stats(OBS), streamed):
        np.testing.assert_allclose(stats.mean, full.mean(0), rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(stats.var, full.var(0, ddof=1), rtol=1e-10, atol=1e-14)
        np.testing.assert_array_equal(stats.minimum, full.min(0))
        np.testing.assert_array_equal(stats.maximum, full.max(0))
        assert stats.count == len(full)
    for stats in (mapped.stats(OBS), streamed):  # every path merges the same chunks: bit-identical
        np.testing.assert_array_equal(stats.mean, ram.stats(OBS).mean)
        np.testing.assert_array_equal(stats.m2, ram.stats(OBS).m2)
    normalizer = ObsNormalizer.from_frames(frames[OBS])
    np.testing.assert_allclose(normalizer.var.numpy(), full.var(0, ddof=1).astype(np.float32), rtol=1e-6)


def test_merged_moments_are_stable_far_from_zero():
    rng = np.random.default_rng(0)
    values = 1e4 + 1e-2 * rng.normal(size=(30_000, 3))  # E[x^2] - E[x]^2 in float64 loses it all
    chunks = np.array_split(values, 37)
    stats = merged(chunks)
    np.testing.assert_allclose(stats.var, values.var(0, ddof=1), rtol=1e-8)
    np.testing.assert_allclose(stats.mean, values.mean(0), rtol=1e-12)
    again = FeatureStats.from_json(stats.to_json())
    np.testing.assert_array_equal(again.m2, stats.m2)


# ----- identical batches, RAM or memmap -----
def assert_same_batches(a, b, batches=3):
    for _ in range(batches):
        x, y = a.sample(), b.sample()
        assert x.keys() == y.keys()
        for key in x:
            assert x[key].dtype == y[key].dtype, key
            np.testing.assert_array_equal(x[key], y[key], err_msg=key)


@pytest.mark.parametrize(
    "goals",
    [
        SamplerConfig(batch_size=64),  # the paper's value and policy goals, subgoals
        SamplerConfig(
            batch_size=64,
            subgoal_steps=3,
            value_goals=GoalDistribution(p_next=0.3, p_future=0.4, p_random=0.3),
            policy_goals=GoalDistribution(p_future=0.8, p_random=0.2, geometric=True, discount=0.9),
        ),
    ],
)
def test_memmap_batches_equal_ram_batches_on_states(state, goals):
    ram = GoalConditionedSampler(state, goals, seed=5, storage="ram")
    mapped = GoalConditionedSampler(state, goals, seed=5, storage="memmap")
    assert (ram.store.storage, mapped.store.storage) == ("ram", "memmap")
    assert_same_batches(ram, mapped)
    assert_same_batches(
        WindowSampler(state, 4, batch_size=32, seed=2, storage="ram"),
        WindowSampler(state, 4, batch_size=32, seed=2, storage="memmap"),
    )


def test_float16_latents_give_identical_float32_batches(latents):
    config = SamplerConfig(batch_size=32, subgoal_steps=4)
    ram = GoalConditionedSampler(latents, config, seed=1, storage="ram", reward_fn=near)
    mapped = GoalConditionedSampler(latents, config, seed=1, storage="memmap", reward_fn=near)
    assert ram.observations.dtype == mapped.observations.dtype == np.float16  # stored at half size
    batch = ram.sample()
    for key in ("observations", "next_observations", "value_goals", "policy_goals", "subgoals"):
        assert batch[key].dtype == np.float32
    episode = latents.episode(int(ram.episode_ids[batch["episode"][0]]))
    np.testing.assert_array_equal(
        batch["subgoals"][0], episode[OBS][batch["subgoal_t"][0]].astype(np.float32)
    )
    mapped.sample()  # the same first batch
    assert_same_batches(ram, mapped)
    windows = WindowSampler(latents, 3, batch_size=8, seed=0, storage="memmap")
    assert_same_batches(WindowSampler(latents, 3, batch_size=8, seed=0, storage="ram"), windows)
    assert windows.sample()["observations"].dtype == windows.sample()["goals"].dtype == np.float32


def test_batches_stay_identical_when_mappings_are_released(latents, monkeypatch):
    released = []
    monkeypatch.setattr(cache.CachedKey, "release", lambda self: released.append(self.path.name))
    ram = GoalConditionedSampler(latents, SamplerConfig(batch_size=16), seed=3, storage="ram", reward_fn=near)
    mapped = GoalConditionedSampler(
        latents, SamplerConfig(batch_size=16), seed=3, storage="memmap", reward_fn=near, resident_limit=-1
    )
    assert_same_batches(ram, mapped, batches=3 * storage.CHECK_EVERY)
    assert len(released) == 3 * len(SAMPLED)  # each mapping, every CHECK_EVERY batches
    released.clear()
    for limit in (None, 10**9):  # no cap, or a cache within the cap: never released
        small = GoalConditionedSampler(
            latents,
            SamplerConfig(batch_size=16),
            seed=3,
            storage="memmap",
            reward_fn=near,
            resident_limit=limit,
        )
        for _ in range(2 * storage.CHECK_EVERY):
            small.sample()
    assert released == []


def test_auto_storage_by_size(latents, monkeypatch):
    assert open_store(latents, SAMPLED).storage == "ram"
    monkeypatch.setattr(storage, "AUTO_MEMMAP_BYTES", 100)
    assert open_store(latents, SAMPLED).storage == "memmap"
    with pytest.raises(ValueError, match=r"storage='disk' is not one of \('auto', 'ram', 'memmap'\)"):
        open_store(latents, SAMPLED, storage="disk")
    with pytest.raises(ConfigError, match=r"data.storage='disk' is not one of"):
        build_config(overrides=["data.storage=disk"])


# ----- the cache on disk -----
def cache_file(dataset, key=OBS, folder=None):
    return cache.cache_path(folder or cache.cache_folder(dataset), "train", key)


def test_cache_is_built_once_and_rebuilt_when_episodes_are_added(tmp_path):
    dataset = write_latents(tmp_path / "d", [6, 7])
    first = open_store(dataset, SAMPLED, storage="memmap")
    path = cache_file(dataset)
    built = path.stat().st_mtime_ns, path.stat().st_ino
    open_store(Dataset(dataset.root), SAMPLED, storage="memmap")
    assert (path.stat().st_mtime_ns, path.stat().st_ino) == built  # unchanged dataset: reused as it is
    assert first.lengths.tolist() == [6, 7]
    extra = write_latents(tmp_path / "more", [6, 7, 8], seed=0)  # the same first two episodes, plus one
    os.replace(episode_path(extra.root, "train", 2), episode_path(dataset.root, "train", 2))
    grown = open_store(Dataset(dataset.root), SAMPLED, storage="memmap")
    assert path.stat().st_ino != built[1]
    assert grown.lengths.tolist() == [6, 7, 8]
    np.testing.assert_array_equal(
        grown.arrays[OBS], open_store(Dataset(dataset.root), [OBS], storage="ram").arrays[OBS]
    )


def test_read_only_dataset_needs_a_cache_dir(tmp_path, monkeypatch):
    dataset = write_latents(tmp_path / "d", [5, 5])
    os.chmod(dataset.root, 0o555)
    try:
        if os.access(dataset.root, os.W_OK):  # root ignores permission bits: make it a read-only mount
            mkdir = Path.mkdir

            def read_only(self, *args, **kwargs):
                if self.is_relative_to(dataset.root):
                    raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(self))
                return mkdir(self, *args, **kwargs)

            monkeypatch.setattr(Path, "mkdir", read_only)
        with pytest.raises(
            DatasetError, match=r"read-only; pass cache_dir=DIR \(hecrl-train: --data.cache-dir DIR"
        ):
            open_store(dataset, SAMPLED, storage="memmap")
        store = open_store(dataset, SAMPLED, storage="memmap", cache_dir=tmp_path / "cache")
        assert cache_file(dataset, folder=cache.cache_folder(dataset, tmp_path / "cache")).is_file()
        assert not (dataset.root / cache.CACHE_FOLDER).exists()
        assert store.lengths.tolist() == [5, 5]
        assert open_store(dataset, SAMPLED, storage="ram").storage == "ram"  # RAM needs no cache
    finally:
        os.chmod(dataset.root, 0o755)


@pytest.mark.parametrize("damage", ["flip a frame byte", "truncate", "garbage header", "wrong magic"])
def test_damaged_cache_is_detected_and_rebuilt(tmp_path, damage):
    dataset = write_latents(tmp_path / "d", [8, 9, 10])
    expected = open_store(dataset, [OBS], storage="ram").arrays[OBS]
    open_store(dataset, [OBS], storage="memmap")
    path = cache_file(dataset)
    data = bytearray(path.read_bytes())
    if damage == "flip a frame byte":
        data[cache.DATA_OFFSET + 37] ^= 0x40
    elif damage == "truncate":
        data = data[: len(data) - 100]
    elif damage == "garbage header":
        data[-20:] = b"x" * 20
    else:
        data[:8] = b"NOTACACH"
    path.write_bytes(bytes(data))
    with pytest.warns(UserWarning, match="rebuilding it"):
        store = open_store(dataset, [OBS], storage="memmap")
    np.testing.assert_array_equal(store.arrays[OBS], expected)
    assert zlib.crc32(path.read_bytes()) != zlib.crc32(bytes(data))  # a new file


def test_cache_format_on_disk(latents):
    store = open_store(latents, [OBS], storage="memmap")
    path = cache_file(latents)
    magic, header_offset, _, _ = cache.PREFIX.unpack(path.read_bytes()[: cache.PREFIX.size])
    assert magic == cache.MAGIC
    frames = store.arrays[OBS]
    assert header_offset == cache.DATA_OFFSET + frames.nbytes  # frames start page-aligned, back to back
    raw = np.frombuffer(path.read_bytes()[cache.DATA_OFFSET : header_offset], dtype=np.float16)
    np.testing.assert_array_equal(raw.reshape(frames.shape), frames)
    assert not frames.flags.writeable


def test_episode_file_entry_is_public_and_a_copy(latents):
    with latents.open_episode(0) as ep:
        entry = ep.entry(OBS)
        assert entry["shape"] == [10, 6, 5] and entry["dtype"] == "<f2" and entry["chunks"] == [[0, 10]]
        entry["shape"][0] = 99
        assert ep.length(OBS) == 10
        with pytest.raises(DatasetError, match="no key 'nope'"):
            ep.entry("nope")
