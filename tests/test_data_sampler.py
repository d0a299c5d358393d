"""The goal-conditioned sampler and the disk-backed readers."""

import numpy as np
import pytest

from hecrl_data.collect import CollectConfig, collect
from hecrl_data.episode_file import DatasetError
from hecrl_data.pool import FrameStream
from hecrl_data.sampler import GoalConditionedSampler, GoalDistribution, SamplerConfig


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("sampler") / "ppp2"
    return collect(CollectConfig(env="HECRL/PPP-Cube-2-v0", episodes=8, out=out, episode_length=60, seed=1))


@pytest.fixture(scope="module")
def sampler(dataset):
    return GoalConditionedSampler(dataset, SamplerConfig(batch_size=256), seed=0)


def test_batch_shapes_and_sources(sampler, dataset):
    b = sampler.sample(256)
    assert b["observations"].shape == (256, 3, 13) and b["actions"].shape == (256, 5)
    ep = dataset.episode(int(b["episode"][0]))
    t = int(b["t"][0])
    np.testing.assert_array_equal(b["observations"][0], ep["observations/observation"][t])
    np.testing.assert_array_equal(b["next_observations"][0], ep["observations/observation"][t + 1])
    np.testing.assert_array_equal(b["actions"][0], ep["actions"][t])
    np.testing.assert_array_equal(b["value_goals"][0], ep["observations/observation"][b["value_goal_t"][0]])


def test_goals_stay_in_their_episode_and_in_the_future(sampler):
    b = sampler.sample(4096)
    T = sampler.lengths[b["episode"]]
    for key in ("value_goal", "policy_goal"):
        assert np.array_equal(b[f"{key}_episode"], b["episode"])  # p_random = 0: never another episode
        assert np.all(b[f"{key}_t"] >= b["t"] + 1) and np.all(b[f"{key}_t"] <= T)
    np.testing.assert_array_equal(b["subgoal_t"], np.minimum(b["t"] + 50, b["policy_goal_t"]))


def test_goal_offset_distributions_match_the_configuration(dataset):
    config = SamplerConfig(
        batch_size=256,
        value_goals=GoalDistribution(p_next=0.3, p_future=0.5, p_random=0.2),
        policy_goals=GoalDistribution(p_next=0.0, p_future=1.0, geometric=True, discount=0.9),
    )
    s = GoalConditionedSampler(dataset, config, seed=1)
    b = s.sample(20000)
    T = s.lengths[b["episode"]]
    i = b["t"]
    # Value goals: next with 0.3, uniform future with 0.5 (which lands on i + 1 w.p. 1 / (T - i)), random 0.2.
    other = b["value_goal_episode"] != b["episode"]
    expected_other = 0.2 * (1 - 1 / len(s.lengths))
    assert abs(other.mean() - expected_other) < 0.015
    same = ~other
    next_rate = (b["value_goal_t"][same] == i[same] + 1).mean()
    expected_next = (0.3 + 0.5 * np.mean(1.0 / (T - i))) / (0.3 + 0.5)
    assert abs(next_rate - expected_next) < 0.02
    # The uniform future part: with jitter v ~ U[0, 1), u = (goal - i - 1 + v) / (T - i) is uniform on [0, 1)
    # exactly when the goal is uniform on {i + 1, ..., T} (KS distance).
    uniform = GoalConditionedSampler(dataset, SamplerConfig(batch_size=256), seed=2).sample(20000)
    jitter = np.random.default_rng(3).uniform(size=20000)
    u = (uniform["policy_goal_t"] - uniform["t"] - 1 + jitter) / (
        s.lengths[uniform["episode"]] - uniform["t"]
    )
    grid = np.linspace(0, 1, 101)
    ks = np.max(np.abs(np.searchsorted(np.sort(u), grid, side="right") / len(u) - grid))
    assert ks < 0.03
    # Geometric offsets: P(offset = k) = 0.1 * 0.9^(k-1), capped at the episode end.
    offset = b["policy_goal_t"] - i
    far = T - i > 40  # rows where the cap is rare
    assert abs(np.mean(offset[far] == 1) - 0.1) < 0.015
    assert (
        abs(
            np.mean(np.minimum(offset[far], 40))
            - np.mean(np.minimum(np.random.default_rng(0).geometric(0.1, 100000), 40))
        )
        < 0.4
    )


def test_reward_is_the_env_success_test_on_next_state_and_goal(sampler, dataset):
    b = sampler.sample(2048)
    achieved, _ = dataset.load(["observations/achieved_goal"])
    a = achieved["observations/achieved_goal"]
    nxt = a[sampler.frame_offsets[b["episode"]] + b["t"] + 1]
    goal = a[sampler.frame_offsets[b["value_goal_episode"]] + b["value_goal_t"]]
    env = dataset.make_env()
    np.testing.assert_array_equal(b["rewards"], env.unwrapped.compute_reward(nxt, goal, {}))
    assert set(np.unique(b["rewards"])) <= {0.0, -1.0}
    assert np.all(b["rewards"][b["value_goal_t"] == b["t"] + 1] == 0.0)  # the goal is s' itself
    assert (b["rewards"] == -1).any()
    assert np.all(b["masks"] == 1.0)


def test_torch_batches(sampler):
    torch = pytest.importorskip("torch")
    b = sampler.sample_torch(32)
    assert isinstance(b["observations"], torch.Tensor) and b["observations"].shape == (32, 3, 13)


def test_bad_sampler_inputs(dataset):
    with pytest.raises(ValueError, match=r"batch_size=100000 is larger than the split's 480 transitions"):
        GoalConditionedSampler(dataset, SamplerConfig(batch_size=100000))
    with pytest.raises(ValueError, match="must be >= 0 and sum to 1"):
        GoalDistribution(p_next=0.5, p_future=0.6)
    with pytest.raises(DatasetError, match="no key 'observations/pixels'"):
        GoalConditionedSampler(dataset, SamplerConfig(batch_size=8, observation_key="observations/pixels"))


@pytest.fixture(scope="module")
def pixel_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("pixels") / "ppp1"
    return collect(
        CollectConfig(
            env="HECRL/PPP-Cube-1-v0",
            episodes=4,
            out=out,
            episode_length=12,
            obs_type="pixels",
            val_fraction=0.0,
            seed=2,
        )
    )


def test_pixel_sampler_reads_from_a_pool(pixel_dataset):
    s = GoalConditionedSampler(pixel_dataset, SamplerConfig(batch_size=16, pool_episodes=2), seed=0)
    assert not s.in_memory
    seen = set()
    for _ in range(30):
        b = s.sample()
        seen.update(b["episode"].tolist())
        row = 3
        ep = pixel_dataset.episode(int(s.episode_ids[b["episode"][row]]))
        np.testing.assert_array_equal(b["observations"][row], ep["observations/observation"][b["t"][row]])
        np.testing.assert_array_equal(b["subgoals"][row], ep["observations/observation"][b["subgoal_t"][row]])
        assert len(np.unique(b["episode"])) <= 2
    assert len(seen) > 2  # the pool turns over


def test_empty_split_is_an_error(pixel_dataset):
    with pytest.raises(DatasetError, match="split 'val' has no complete episodes"):
        GoalConditionedSampler(pixel_dataset, SamplerConfig(batch_size=8), split="val")


def test_frame_stream_yields_dataset_frames(pixel_dataset):
    stream = iter(FrameStream(pixel_dataset, batch_size=8, buffer_frames=32, seed=0))
    frames = next(stream)
    assert frames.shape == (8, 2, 128, 128, 3) and frames.dtype == np.uint8
    everything = np.concatenate([ep["observations/observation"] for ep in pixel_dataset.iter_episodes()])
    flat = everything.reshape(len(everything), -1)
    for frame in frames:
        assert (flat == frame.reshape(-1)).all(axis=1).any()


def test_reader_thread_failures_reach_the_caller(pixel_dataset, tmp_path, monkeypatch):
    import shutil
    import time

    from hecrl_data.dataset import Dataset

    shutil.copytree(pixel_dataset.root, tmp_path / "copy")
    ds = Dataset(tmp_path / "copy")
    sampler = GoalConditionedSampler(ds, SamplerConfig(batch_size=4, pool_episodes=2), seed=0)
    stream = iter(FrameStream(ds, batch_size=4, buffer_frames=8, seed=0))
    next(stream)
    for index in ds.episodes():
        if index not in sampler.pool.snapshot():
            (ds.root / "episodes" / f"train-{index:06d}.zip").unlink()
    with pytest.raises(DatasetError, match="reader thread failed"):
        for _ in range(200):
            sampler.sample()
            time.sleep(0.01)
    sampler.close()

    from hecrl_data.episode_file import EpisodeFile

    def broken(*args, **kwargs):
        raise DatasetError("disk gone")

    # The stream's thread reads through files it already opened: break the read itself.
    monkeypatch.setattr(EpisodeFile, "read", broken)
    with pytest.raises(DatasetError, match="reader thread failed: disk gone"):
        for _ in range(500):
            next(stream)
