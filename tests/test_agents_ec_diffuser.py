"""EC-Diffuser: the window sampler's layout, equivariance, EMA schedule, a learning signal, checkpoints."""

import numpy as np
import pytest
import torch

from hecrl_agents.ec_diffuser import ECDiffuser, ECDiffuserConfig, TrajectoryDenoiser, window_stats
from hecrl_data.dataset import write_dataset as write_arrays
from hecrl_data.episode_file import DatasetError
from hecrl_data.windows import WindowSampler

TINY = dict(embed_dim=32, hidden_dim=32, heads=4, layers=2, precision="float32")


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Tiny models gain nothing from threads, and OpenMP threads on a busy CPU slow them down a lot."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def write_dataset(root, episodes, obs_dtype=np.float32):
    """A dataset directory from (frames (T + 1, M, F), actions (T, A)) pairs (train split)."""
    arrays = (
        {"observations/observation": frames.astype(obs_dtype), "actions": actions.astype(np.float32)}
        for frames, actions in episodes
    )
    return write_arrays(root, arrays, {"env_id": "synthetic"})


@pytest.fixture(scope="module")
def labelled(tmp_path_factory):
    """Episodes of 3, 7 and 12 transitions whose frames and actions name (episode, index)."""
    episodes = []
    for e, T in enumerate([3, 7, 12]):
        j = np.arange(T + 1, dtype=np.float32)
        frames = np.stack([np.stack([np.full_like(j, e), j, np.full_like(j, m)], -1) for m in range(2)], 1)
        actions = np.stack([np.full(T, e + 1.0), np.arange(T) + 100.0], -1)
        episodes.append((frames, actions))
    return write_dataset(tmp_path_factory.mktemp("windows") / "labelled", episodes)


def test_window_layout_goal_slot_padding_and_zero_action(labelled):
    H = 5
    sampler = WindowSampler(labelled, horizon=H, batch_size=8, seed=0)
    b = sampler.sample(3000)
    assert b["observations"].shape == (3000, H, 2, 3) and b["actions"].shape == (3000, H, 2)
    assert b["goals"].shape == (3000, 2, 3)
    T = sampler.lengths[b["episode"]]
    assert np.all(b["t"] >= 0) and np.all(b["t"] < T)
    for row in range(3000):
        e, t, length = b["episode"][row], b["t"][row], T[row]
        obs, act = b["observations"][row], b["actions"][row]
        assert np.all(obs[:, :, 0] == e)
        np.testing.assert_array_equal(b["goals"][row][:, 1], length)  # the episode's final frame
        for k in range(H):
            if k < H - 1 and t + k < length:
                assert np.all(obs[k, :, 1] == t + k) and act[k].tolist() == [e + 1, 100 + t + k]
            else:  # the goal slot, and past the episode's end its repeats: final frame, zero action
                assert np.all(obs[k, :, 1] == length) and act[k].tolist() == [0.0, 0.0]
    # a start is uniform over all transitions: episodes appear in proportion to their length
    share = np.bincount(b["episode"], minlength=3) / 3000
    np.testing.assert_allclose(share, np.array([3, 7, 12]) / 22, atol=0.03)
    assert WindowSampler(labelled, horizon=H, batch_size=8, seed=0).sample(5)["t"].tolist() == (
        WindowSampler(labelled, horizon=H, batch_size=8, seed=0).sample(5)["t"].tolist()
    )


def test_window_sampler_errors(labelled, tmp_path):
    with pytest.raises(ValueError, match="horizon=1"):
        WindowSampler(labelled, horizon=1)
    with pytest.raises(ValueError, match="22 transitions, fewer than batch_size=64"):
        WindowSampler(labelled, batch_size=64)
    pixels = [(np.zeros((3, 4, 4, 3)), np.zeros((2, 2)))]
    with pytest.raises(DatasetError, match="float entity frames"):
        WindowSampler(write_dataset(tmp_path / "pixels", pixels, obs_dtype=np.uint8), batch_size=1)


def test_denoiser_is_permutation_equivariant_over_entities():
    torch.manual_seed(0)
    net = TrajectoryDenoiser(feature_dim=3, action_dim=2, config=ECDiffuserConfig(**TINY))
    actions, entities = torch.randn(4, 5, 2), torch.randn(4, 5, 6, 3)
    t = torch.tensor([0, 3, 7, 9])
    perm = torch.randperm(6)
    a, e = net(actions, entities, t)
    a_p, e_p = net(actions, entities[:, :, perm], t)
    torch.testing.assert_close(a_p, a, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(e_p, e[:, :, perm], atol=1e-5, rtol=1e-5)
    assert net(actions, entities[:, :, :2], t)[1].shape == (4, 5, 2, 3)  # any number of entities


def random_agent(seed=0, m=2, f=3, a=2, **cfg):
    rng = np.random.default_rng(123)
    stats = window_stats(rng.normal(size=(50, m, f)), rng.uniform(-1, 1, (50, a)))
    return ECDiffuser((m, f), a, stats, ECDiffuserConfig(**{**TINY, **cfg}), seed=seed)


def random_batch(rng, b=16, h=5, m=2, f=3, a=2):
    return {
        "observations": rng.normal(size=(b, h, m, f)).astype(np.float32),
        "actions": rng.uniform(-1, 1, (b, h, a)).astype(np.float32),
    }


def test_update_is_deterministic_and_the_ema_follows_the_schedule():
    rng = np.random.default_rng(0)
    batches = [random_batch(rng) for _ in range(6)]
    one, two = random_agent(ema_every=2, ema_start=4), random_agent(ema_every=2, ema_start=4)
    for i, batch in enumerate(batches):
        before = [p.clone() for p in one.ema.parameters()]
        m1, m2 = one.update(batch), two.update(batch)
        assert m1 == m2 and np.isfinite(m1["loss"])
        online, ema = list(one.denoiser.parameters()), list(one.ema.parameters())
        if i in (0, 2):  # copies before ema_start
            assert all(torch.equal(e, o) for e, o in zip(ema, online, strict=True))
        elif i == 4:  # the first average
            for e, old, o in zip(ema, before, online, strict=True):
                torch.testing.assert_close(e, 0.995 * old + 0.005 * o)
        else:  # untouched
            assert all(torch.equal(e, old) for e, old in zip(ema, before, strict=True))


def test_bfloat16_update_and_act_are_finite():
    agent = random_agent(precision="bfloat16")
    rng = np.random.default_rng(2)
    assert all(np.isfinite(v) for v in agent.update(random_batch(rng)).values())
    actions = agent.act(rng.normal(size=(3, 2, 3)), rng.normal(size=(3, 2, 3)))
    assert actions.shape == (3, 2) and actions.dtype == np.float32 and np.all(np.abs(actions) <= 1)


def test_checkpoint_round_trip_gives_identical_actions_and_updates(tmp_path):
    rng = np.random.default_rng(1)
    agent = random_agent()
    for _ in range(3):
        agent.update(random_batch(rng))
    torch.save(agent.checkpoint(), tmp_path / "ckpt.pt")
    restored = random_agent(seed=5)
    restored.load_checkpoint(torch.load(tmp_path / "ckpt.pt", weights_only=False))
    obs, goal = rng.normal(size=(4, 2, 3)), rng.normal(size=(4, 2, 3))
    agent.reset_episode()
    restored.reset_episode()
    np.testing.assert_array_equal(agent.act(obs, goal), restored.act(obs, goal))
    batch = random_batch(rng)
    assert agent.update(batch) == restored.update(batch)  # optimiser and training noise restored
    # test-time noise is reseeded by reset_episode: the same call again gives the same actions
    agent.reset_episode()
    first = agent.act(obs, goal)
    agent.reset_episode()
    np.testing.assert_array_equal(first, agent.act(obs, goal))


def test_bad_inputs_fail_clearly():
    agent = random_agent()
    obs = np.zeros((2, 2, 3), np.float32)
    assert agent.act(np.zeros((2, 5, 3)), np.zeros((2, 5, 3))).shape == (2, 2)  # M may change
    with pytest.raises(ValueError, match=r"\(2, 2, 4\).*F = 3 features"):
        agent.act(np.zeros((2, 2, 4)), np.zeros((2, 2, 4)))
    with pytest.raises(ValueError, match="differ in shape"):
        agent.act(obs, np.zeros((2, 3, 3)))
    with pytest.raises(ValueError, match=r"expected \(B, 5, M, 3\)"):
        agent.update(random_batch(np.random.default_rng(0), h=4))
    with pytest.raises(ValueError, match="horizon=1"):
        ECDiffuserConfig(horizon=1)
    with pytest.raises(ValueError, match=r"entity observations \(M, F\)"):
        ECDiffuser((6,), 2, window_stats(np.zeros((3, 1, 6)), np.zeros((3, 2))))
    with pytest.raises(ValueError, match=r"checkpoint is for observations \(2, 4\)"):
        agent.load_checkpoint(random_agent(f=4).checkpoint())
    action, _ = agent.predict({"observation": obs[0], "goal": obs[0]}, episode_start=np.array([True]))
    assert action.shape == (2,) and np.all(np.abs(action) <= 1)


def test_from_dataset_limits(labelled):
    agent = ECDiffuser.from_dataset(labelled, ECDiffuserConfig(**TINY))
    assert agent.obs_shape == (2, 3) and agent.action_dim == 2
    torch.testing.assert_close(agent.obs_low, torch.tensor([0.0, 0.0, 0.0]))
    torch.testing.assert_close(agent.obs_high, torch.tensor([2.0, 12.0, 1.0]))
    torch.testing.assert_close(agent.action_low, torch.tensor([1.0, 100.0]))
    torch.testing.assert_close(agent.action_high, torch.tensor([3.0, 111.0]))
    const = window_stats(np.ones((4, 2, 1)), np.zeros((4, 1)))
    widened = ECDiffuser((2, 1), 1, const, ECDiffuserConfig(**TINY))
    assert widened.obs_low.tolist() == [0.0] and widened.obs_high.tolist() == [2.0]  # constant dims +-1


def test_learns_a_goal_directed_action(tmp_path):
    """One entity [p, 0]; one-step episodes p' = p + a / 2 with a ~ U[-1, 1], so the action to execute
    is a = 2 (goal_p - p): a function of state and goal (every later slot is the padded goal)."""
    rng = np.random.default_rng(0)
    episodes = []
    for _ in range(300):
        a, p = rng.uniform(-1, 1), rng.uniform(-1, 1)
        episodes.append((np.array([[[p, 0.0]], [[p + a / 2, 0.0]]]), np.array([[a]])))
    dataset = write_dataset(tmp_path / "toy", episodes)
    # a high learning rate so that a tiny model gets there within a few hundred updates
    cfg = ECDiffuserConfig(**TINY, lr=3e-3, ema_every=1, ema_start=10**9)  # acts with the online weights
    agent = ECDiffuser.from_dataset(dataset, cfg, seed=0)
    sampler = WindowSampler(dataset, horizon=cfg.horizon, batch_size=64, seed=0)
    test = WindowSampler(dataset, horizon=cfg.horizon, seed=1).sample(128)

    def error():
        agent.reset_episode()
        return np.abs(agent.act(test["observations"][:, 0], test["goals"]) - test["actions"][:, 0]).mean()

    before = error()
    for _ in range(400):
        metrics = agent.update(sampler.sample())
    after = error()
    assert np.isfinite(metrics["loss"])
    assert after < 0.3 * before, (before, after)  # about 0.47 -> 0.04 with these seeds
