"""Entity-centric agents: EIT symmetry, the diffusion schedule, a bimodal toy, Algorithm 1, errors."""

import numpy as np
import pytest
import torch

from hecrl_agents.diffusion import CosineSchedule, DiffuserConfig, SubgoalDiffuser, sinusoidal_embedding
from hecrl_agents.ec_agents import ECIQL, ECSGIQL, SGIQLConfig, combine
from hecrl_agents.eit import EITActor, EITConfig, EITSubgoalActor, EITTwinQ, EITValue
from hecrl_agents.normalizer import ObsNormalizer
from hecrl_agents.subgoals import chamfer_distance, select_subgoals

SMALL_EIT = EITConfig(embed_dim=32, heads=4, hidden_dim=64)
SMALL_DIFFUSER = DiffuserConfig(embed_dim=32, heads=4, layers=2, hidden_dim=64)


def _networks(config=SMALL_EIT, f=7, a=3):
    torch.manual_seed(0)
    return EITValue(f, config), EITActor(f, a, config), EITTwinQ(f, a, config), EITSubgoalActor(f, config)


def test_eit_is_permutation_invariant_and_size_agnostic():
    value, actor, critic, subgoal = _networks()
    # Q's AdaLN gates start at zero (Q constant); perturb them so the test sees a real function.
    with torch.no_grad():
        for p in critic.parameters():
            p.add_(0.05 * torch.randn_like(p))
    for m in (2, 4, 7):
        s, g, a = torch.randn(5, m, 7), torch.randn(5, m, 7), torch.rand(5, 3) * 2 - 1
        perm_s, perm_g = torch.randperm(m), torch.randperm(m)
        s2, g2 = s[:, perm_s], g[:, perm_g]
        torch.testing.assert_close(value(s2, g2), value(s, g), atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(actor(s2, g2), actor(s, g), atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(critic(s2, a, g2), critic(s, a, g), atol=1e-5, rtol=1e-5)
        # the subgoal model is equivariant in the state's entities and invariant in the goal's
        torch.testing.assert_close(subgoal(s2, g2), subgoal(s, g)[:, perm_s], atol=1e-5, rtol=1e-5)
        assert (
            value(s, g).shape == (5,) and critic(s, a, g).shape == (2, 5) and subgoal(s, g).shape == (5, m, 7)
        )


def test_eit_views_permutation_within_a_view_only():
    config = EITConfig(embed_dim=32, heads=4, hidden_dim=64, views=2, particle_split=True)
    torch.manual_seed(0)
    value = EITValue(14, config)
    s, g = torch.randn(3, 8, 14), torch.randn(3, 8, 14)
    within = torch.cat([torch.randperm(4), 4 + torch.randperm(4)])
    torch.testing.assert_close(value(s[:, within], g), value(s, g), atol=1e-5, rtol=1e-5)
    across = torch.tensor([4, 5, 6, 7, 0, 1, 2, 3])  # swaps the views: not a symmetry
    assert not torch.allclose(value(s[:, across], g), value(s, g), atol=1e-4)
    with pytest.raises(ValueError, match="7 entity tokens do not split into 2 equal views"):
        value(torch.randn(1, 7, 14), torch.randn(1, 7, 14))


def test_q_starts_constant_and_its_gates_get_gradients():
    _, _, critic, _ = _networks()
    s, g, a = torch.randn(6, 3, 7), torch.randn(6, 3, 7), torch.rand(6, 3)
    q = critic(s, a, g)
    assert torch.allclose(q, q[:, :1].expand_as(q))
    q.sum().backward()
    encoder = critic.critics[0].encoder
    # At zero gates only the last modulations see the input; once they move, the earlier ones do too.
    assert encoder.aggregate.modulation.weight.grad.abs().sum() > 0
    assert encoder.final_modulation.weight.grad.abs().sum() > 0
    assert encoder.self1.modulation.weight.grad.abs().sum() == 0
    torch.optim.SGD(critic.parameters(), lr=0.1).step()
    critic.zero_grad()
    critic(s, a, g).sum().backward()
    assert encoder.self1.modulation.weight.grad.abs().sum() > 0


def test_open_critic_init_starts_q_as_a_function_of_state_and_goal():
    """``eit.critic_init=open`` (a diagnosis switch): Q's blocks start as plain blocks, not the identity."""
    config = EITConfig(embed_dim=32, heads=4, hidden_dim=64, critic_init="open")
    _, _, critic, _ = _networks(config)
    s, g, a = torch.randn(6, 3, 7), torch.randn(6, 3, 7), torch.rand(6, 3)
    q = critic(s, a, g)
    assert not torch.allclose(q, q[:, :1].expand_as(q)), "s and g reach Q at initialisation"
    torch.testing.assert_close(critic(s, torch.rand(6, 3), g), q)  # the action does not, yet
    q.sum().backward()
    encoder = critic.critics[0].encoder
    for block in (encoder.self1, encoder.cross, encoder.self2, encoder.aggregate):
        assert block.mlp[0].weight.grad.abs().sum() > 0
        assert block.modulation.weight.grad.abs().sum() > 0  # the action's weights learn from update 1


def _critic_sees_s_a_g_and_is_invariant(critic_action: str):
    """A twin EIT critic with ``critic_action``, its inputs and Q: checks that Q varies with s, a and g
    at initialisation and is invariant to the entities' order."""
    config = EITConfig(embed_dim=32, heads=4, hidden_dim=64, critic_action=critic_action)
    _, _, critic, _ = _networks(config)
    s, g, a = torch.randn(6, 3, 7), torch.randn(6, 3, 7), torch.rand(6, 3) * 2 - 1
    q = critic(s, a, g)
    assert q.shape == (2, 6)
    assert not torch.allclose(q, q[:, :1].expand_as(q)), "s and g reach Q at initialisation"
    assert not torch.allclose(critic(s, -a, g), q), "the action reaches Q at initialisation"
    assert not torch.allclose(critic(s, a, torch.randn(6, 3, 7)), q), "the goal reaches Q at initialisation"
    perm = torch.randperm(3)
    torch.testing.assert_close(critic(s[:, perm], a, g[:, torch.randperm(3)]), q, atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="critic_init"):
        EITConfig(critic_action=critic_action, critic_init="open")
    return config, critic, (s, a, g), q


def test_token_critic_sees_state_goal_and_action_from_the_start_and_stays_invariant():
    """``eit.critic_action=token``: the action is one more token, so Q is a function of s, a and g at
    initialisation (the reference's AdaLN-Zero Q is constant there) and stays permutation invariant."""
    _, critic, _, q = _critic_sees_s_a_g_and_is_invariant("token")
    q.sum().backward()
    encoder = critic.critics[0].encoder
    for block in (encoder.self1, encoder.cross, encoder.self2, encoder.aggregate):
        assert block.modulation is None
        assert block.mlp[0].weight.grad.abs().sum() > 0
    assert critic.critics[0].action_embedding[0].weight.grad.abs().sum() > 0


def test_head_critic_takes_the_action_beside_the_eits_summary_and_stays_invariant():
    """``eit.critic_action=head``: Q's encoder has V's plain blocks over (s, g) alone and the embedded
    action joins its summary at the head, so Q varies with s, a and g from initialisation, its blocks
    have no action modulation, and Q stays permutation invariant."""
    config, critic, (s, a, g), q = _critic_sees_s_a_g_and_is_invariant("head")
    first = critic.critics[0]
    assert first.head[0].in_features == 2 * config.embed_dim
    encoder = first.encoder
    assert all(b.modulation is None for b in (encoder.self1, encoder.cross, encoder.self2, encoder.aggregate))
    z = encoder(s, g)
    torch.testing.assert_close(
        first.head(torch.cat([z, first.action_embedding(a)], -1)).squeeze(-1), q[0], atol=1e-6, rtol=1e-6
    )
    a = a.clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(first(s, a, g).sum(), a)
    assert grad.abs().sum() > 0  # the actor gets a Q gradient through the head from update 1


def test_critic_head_norm_switch_gives_q_the_value_heads_shape():
    """``eit.critic_head_norm=false``: Q's head is V's (no LayerNorm after each GELU); the default keeps
    the reference's three, and checkpoints of either load only into the same shape."""
    config = EITConfig(embed_dim=32, heads=4, hidden_dim=64, critic_action="token")
    plain = EITConfig(embed_dim=32, heads=4, hidden_dim=64, critic_action="token", critic_head_norm=False)
    value, _, normed, _ = _networks(config)
    _, _, unnormed, _ = _networks(plain)

    def norms(module):
        return sum(isinstance(m, torch.nn.LayerNorm) for m in module.head)

    assert [norms(c) for c in normed.critics] == [3, 3] and [norms(c) for c in unnormed.critics] == [0, 0]
    assert [type(m) for m in unnormed.critics[0].head] == [type(m) for m in value.head]
    s, g, a = torch.randn(6, 3, 7), torch.randn(6, 3, 7), torch.rand(6, 3) * 2 - 1
    assert unnormed(s, a, g).shape == (2, 6)
    with pytest.raises(RuntimeError, match="state_dict"):
        unnormed.load_state_dict(normed.state_dict())


def test_mlp_actor_switch_gives_ec_iql_gciqls_policy_network():
    """``eit.actor=mlp``: EC-IQL's EIT V and Q with GCIQL's flat actor, which trains through the same
    update and refuses another entity count with the reason."""
    from hecrl_agents.iql import IQLConfig
    from hecrl_agents.networks import FlatEntityActor

    eit = EITConfig(embed_dim=32, heads=4, hidden_dim=64, actor="mlp")
    agent = ECIQL(
        (3, 5), 2, ObsNormalizer(np.zeros(5), np.ones(5)), IQLConfig(hidden_dim=32, num_layers=2), eit=eit
    )
    assert isinstance(agent.actor, FlatEntityActor) and isinstance(agent.value, EITValue)
    before = [p.detach().clone() for p in agent.actor.parameters()]
    metrics = agent.update(_batch())
    assert np.isfinite(metrics["actor/loss"])
    assert all(not torch.equal(b, p) for b, p in zip(before, agent.actor.parameters(), strict=True))
    assert agent.act(np.zeros((1, 3, 5), np.float32), np.zeros((1, 3, 5), np.float32)).shape == (1, 2)
    with pytest.raises(ValueError, match="ties the agent to its training entity count"):
        agent.act(np.zeros((1, 4, 5), np.float32), np.zeros((1, 4, 5), np.float32))


def test_mlp_value_networks_switch_gives_ec_iql_gciqls_v_and_q():
    """``eit.value_networks=mlp``: GCIQL's V and twin Q under EC-IQL's EIT policy; they train through
    the same update, refuse another entity count, and refuse the EIT critic's switches."""
    from hecrl_agents.eit import EITActor
    from hecrl_agents.iql import IQLConfig
    from hecrl_agents.networks import FlatEntityTwinQ, FlatEntityValue

    eit = EITConfig(embed_dim=32, heads=4, hidden_dim=64, value_networks="mlp")
    agent = ECIQL(
        (3, 5), 2, ObsNormalizer(np.zeros(5), np.ones(5)), IQLConfig(hidden_dim=32, num_layers=2), eit=eit
    )
    assert isinstance(agent.actor, EITActor)
    assert isinstance(agent.value, FlatEntityValue) and isinstance(agent.critic, FlatEntityTwinQ)
    nets = (agent.value, agent.critic)
    before = [[p.detach().clone() for p in net.parameters()] for net in nets]
    metrics = agent.update(_batch())
    assert np.isfinite(metrics["value/grad_norm"]) and np.isfinite(metrics["critic/grad_norm"])
    for old, net in zip(before, nets, strict=True):
        assert all(not torch.equal(b, p) for b, p in zip(old, net.parameters(), strict=True))
    assert agent.values(np.zeros((1, 3, 5), np.float32), np.zeros((1, 3, 5), np.float32)).shape == (1,)
    with pytest.raises(ValueError, match="ties the agent to its training entity count"):
        agent.values(np.zeros((1, 4, 5), np.float32), np.zeros((1, 4, 5), np.float32))
    with pytest.raises(ValueError, match="no EIT critic for eit.critic_action"):
        EITConfig(value_networks="mlp", critic_action="token")


@pytest.mark.parametrize(
    ("switch", "flat_value", "flat_critic"), [("mlp_v", True, False), ("mlp_q", False, True)]
)
def test_value_networks_switch_splits_v_from_q(switch, flat_value, flat_critic):
    """``eit.value_networks`` mlp_v / mlp_q: one of V and Q is GCIQL's MLP, the other the EIT; both train
    through the same update, and the EIT critic's switches are refused only when Q is the MLP."""
    from hecrl_agents.eit import EITTwinQ, EITValue
    from hecrl_agents.iql import IQLConfig
    from hecrl_agents.networks import FlatEntityTwinQ, FlatEntityValue

    eit = EITConfig(embed_dim=32, heads=4, hidden_dim=64, value_networks=switch)
    agent = ECIQL(
        (3, 5), 2, ObsNormalizer(np.zeros(5), np.ones(5)), IQLConfig(hidden_dim=32, num_layers=2), eit=eit
    )
    assert isinstance(agent.value, FlatEntityValue if flat_value else EITValue)
    assert isinstance(agent.critic, FlatEntityTwinQ if flat_critic else EITTwinQ)
    nets = (agent.value, agent.critic)
    trainable = [[p for p in net.parameters() if p.requires_grad] for net in nets]
    before = [[p.detach().clone() for p in ps] for ps in trainable]
    for _ in range(3):  # the EIT critic's zero-initialised AdaLN passes no gradient to all of it at first
        agent.update(_batch())
    for old, ps in zip(before, trainable, strict=True):
        assert any(not torch.equal(b, p) for b, p in zip(old, ps, strict=True))
    if flat_critic:
        with pytest.raises(ValueError, match="no EIT critic for eit.critic_init"):
            EITConfig(value_networks=switch, critic_init="open")
    else:
        assert EITConfig(value_networks=switch, critic_init="open").critic_init == "open"


def test_cosine_schedule_matches_the_spec_table():
    sch = CosineSchedule(10)
    betas = [0.0279, 0.0755, 0.1244, 0.1772, 0.2373, 0.3099, 0.4040, 0.5370, 0.7438, 0.999]
    abar = [0.9721, 0.8987, 0.7869, 0.6475, 0.4938, 0.3408, 0.2031, 0.0941, 0.0241, 2.4e-5]
    post = [0.0, 0.0208, 0.0591, 0.1071, 0.1653, 0.2379, 0.3342, 0.4723, 0.6905, 0.9750]
    np.testing.assert_allclose(sch.betas.numpy(), betas, atol=1e-4)
    np.testing.assert_allclose(sch.alphas_cumprod.numpy(), abar, atol=1e-4, rtol=2e-2)
    np.testing.assert_allclose(sch.posterior_variance.numpy(), post, atol=1e-4)
    emb = sinusoidal_embedding(torch.tensor([0, 3]), 64)
    assert emb.shape == (2, 64)
    torch.testing.assert_close(emb[0], torch.cat([torch.zeros(32), torch.ones(32)]))
    freqs = torch.exp(-np.log(10000.0) * torch.arange(32) / 31)
    torch.testing.assert_close(emb[1, :32], torch.sin(3 * freqs))


@pytest.mark.parametrize(
    "precision",
    ["float32", pytest.param("bfloat16", marks=pytest.mark.slow)],  # bf16: the slowest test
)
def test_diffuser_samples_both_modes_where_mse_averages(precision):
    """Subgoals are +1 or -1 (50/50) for the same (state, goal): the diffuser must sample both modes and
    not the mean; a deterministic MSE regressor (the AWR model without weights) lands in between. The
    same holds when both train and sample under bfloat16 autocast (the agents' default)."""
    autocast = torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bfloat16")
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    diffuser = SubgoalDiffuser(2, SMALL_DIFFUSER)
    regressor = EITSubgoalActor(2, SMALL_EIT)
    opt_d = torch.optim.Adam(diffuser.parameters(), lr=2e-3)
    opt_r = torch.optim.Adam(regressor.parameters(), lr=2e-3)
    s = torch.zeros(256, 1, 2)
    g = torch.ones(256, 1, 2)
    for _ in range(400):
        sign = torch.where(torch.rand(256, 1, 1, generator=gen) < 0.5, -1.0, 1.0)
        target = sign * torch.ones(256, 1, 2)
        with autocast:
            loss = diffuser.loss(s, target, g, generator=gen)
            mse = (regressor(s, g).float() - target).square().mean()
        opt_d.zero_grad()
        loss.backward()
        opt_d.step()
        opt_r.zero_grad()
        mse.backward()
        opt_r.step()
    with autocast:
        samples = diffuser.sample(s[:1], g[:1], 400, generator=gen)[0, :, 0, 0]
    upper, lower = (samples > 0.5).float().mean(), (samples < -0.5).float().mean()
    between = (samples.abs() < 0.5).float().mean()
    # Both modes clearly present; after 400 updates their weights are only roughly 50/50 and move with
    # float rounding (decoding only the subgoal slot, a 4e-6 change of epsilon-hat, gave 0.79/0.21).
    assert upper > 0.15 and lower > 0.15, (upper, lower)
    assert between < 0.1, between
    assert regressor(s[:1], g[:1]).abs().max() < 0.3


def _select(v, r, direct, threshold=-30.0, use_filter=True, strict=False):
    v, r = torch.tensor([v], dtype=torch.float32), torch.tensor([r], dtype=torch.float32)
    candidates = torch.arange(v.shape[1], dtype=torch.float32).view(1, -1, 1, 1) + 10
    goal = torch.full((1, 1, 1), -1.0)
    chosen, info = select_subgoals(
        candidates, goal, v, r, torch.tensor([direct]), threshold, use_filter, strict
    )
    return float(chosen), info


def test_algorithm_1_filter_argmax_fallback_and_ties():
    # candidates 10, 11, 12; v = closeness to goal, r = reachability
    assert _select([-5, -3, -4], [-10, -10, -10], -50)[0] == 11  # argmax of v
    assert _select([-5, -3, -4], [-10, -40, -10], -50)[0] == 12  # 11 is filtered (r < R)
    assert _select([-5, -3, -4], [-10, -30, -10], -50)[0] == 11  # r == R is kept (code's rule)
    assert _select([-5, -3, -4], [-10, -30, -10], -50, strict=True)[0] == 12  # paper's rule: r > R
    value, info = _select([-5, -3, -4], [-40, -40, -40], -50)
    assert value == -1 and bool(info["fallback"]) and int(info["kept"]) == 0  # empty filter -> goal
    assert _select([-5, -3, -4], [-10, -10, -10], -2)[0] == -1  # V(s, g) > v* -> goal
    assert _select([-5, -3, -4], [-10, -10, -10], -3)[0] == 11  # tie keeps the subgoal (code)
    assert _select([-5, -3, -4], [-10, -10, -10], -3, strict=True)[0] == -1  # paper: v* <= V(s,g) -> goal
    assert _select([-3, -3, -4], [-10, -10, -10], -50)[0] == 10  # argmax ties: the first
    # Max Value (no filter): never falls back, even to an unreachable candidate and a closer goal
    assert _select([-5, -3, -4], [-90, -90, -90], -1, use_filter=False)[0] == 11


class _StubDiffuser(torch.nn.Module):
    """Candidates whose first feature is the candidate index / 100; counts its calls."""

    def __init__(self):
        super().__init__()
        self.calls = 0

    def sample(self, s, g, n, generator=None, denoise=None):
        self.calls += 1
        out = torch.zeros(len(s), n, *s.shape[1:])
        out[..., 0] = torch.arange(n, dtype=torch.float32).view(1, n, 1) / 100
        return out


class _StubValue(torch.nn.Module):
    """V(x, y) = -|x0 - y0| (first feature of the first entity); counts calls and rows."""

    def __init__(self):
        super().__init__()
        self.calls, self.rows = 0, 0

    def forward(self, x, y):
        self.calls += 1
        self.rows += len(x)
        return -(x[:, 0, 0] - y[:, 0, 0]).abs()


def _stubbed_agent(**sgiql):
    normalizer = ObsNormalizer(np.zeros(3), np.ones(3) - 1e-6)  # identity normalisation
    agent = ECSGIQL((2, 3), 2, normalizer, eit=SMALL_EIT, sgiql=SGIQLConfig(diffuser=SMALL_DIFFUSER, **sgiql))
    agent.subgoal_model = _StubDiffuser()
    agent.value = _StubValue()
    return agent


def test_subgoal_selection_is_one_batched_call_and_follows_the_budget():
    agent = _stubbed_agent(num_samples=256, subgoal_interval=3, num_subgoals=2, reachability_threshold=-100)
    obs = np.zeros((1, 2, 3), np.float32)
    goal = np.zeros((1, 2, 3), np.float32)
    goal[0, 0, 0] = 4.0  # the best candidate is index 255 (closest to the goal, reachable)
    agent.reset_episode()
    picked = []
    for _ in range(12):
        agent.act(obs, goal)
        picked.append(float(agent.current_subgoals()[0, 0, 0]))
    assert agent.subgoal_model.calls == 2  # t = 0 and t = 3; then the budget of 2 is spent
    assert agent.value.calls == 2 and agent.value.rows == 2 * (2 * 256 + 1)  # one batched V call each
    np.testing.assert_allclose(picked, [2.55] * 6 + [4.0] * 6, rtol=1e-5)  # then straight to the goal
    agent.reset_episode()  # a new episode: a fresh budget
    agent.act(obs, goal)
    assert agent.subgoal_model.calls == 3


def test_ablation_switches():
    obs = np.zeros((1, 2, 3), np.float32)
    goal = np.zeros((1, 2, 3), np.float32)
    goal[0, 0, 0] = 0.05
    close_to_goal = _stubbed_agent(num_samples=8, reachability_threshold=-0.02)
    close_to_goal.act(obs, goal)  # reachable candidates 0, 0.01, 0.02; 0.02 is closest to the goal
    assert close_to_goal.current_subgoals()[0, 0, 0] == pytest.approx(0.02, abs=1e-6)
    max_value = _stubbed_agent(num_samples=8, reachability_threshold=-0.02, use_filter=False)
    max_value.act(obs, goal)  # no filter: candidate 0.05 = the goal's value
    assert max_value.current_subgoals()[0, 0, 0] == pytest.approx(0.05, abs=1e-6)
    random_sample = _stubbed_agent(num_samples=1, use_filter=False)
    random_sample.act(obs, goal)
    assert random_sample.current_subgoals()[0, 0, 0] == 0.0 and random_sample.value.calls == 0
    ec_iql = _stubbed_agent(disable_subgoals=True)
    ec_iql.act(obs, goal)
    assert ec_iql.subgoal_model.calls == 0 and ec_iql.current_subgoals()[0, 0, 0] == pytest.approx(0.05)


def test_bad_input_is_refused_clearly():
    with pytest.raises(ValueError, match="num_samples must be >= 1, got 0"):
        SGIQLConfig(num_samples=0).check()
    with pytest.raises(ValueError, match="subgoal_interval must be >= 1, got 0"):
        SGIQLConfig(subgoal_interval=0).check()
    with pytest.raises(ValueError, match="generator='gan' is not one of"):
        SGIQLConfig(generator="gan").check()
    agent = ECSGIQL((3, 5), 2, ObsNormalizer(np.zeros(5), np.ones(5)), eit=SMALL_EIT)
    with pytest.raises(ValueError, match=r"entity dimension F=5 of its checkpoint"):
        agent.act(np.zeros((1, 3, 6), np.float32), np.zeros((1, 3, 6), np.float32))
    with pytest.raises(ValueError, match="entity observations"):
        ECIQL((15,), 2, ObsNormalizer(np.zeros(15), np.ones(15)))
    diffuser = SubgoalDiffuser(5, SMALL_DIFFUSER)
    with pytest.raises(ValueError, match="num_samples must be >= 1"):
        diffuser.sample(torch.zeros(1, 3, 5), torch.zeros(1, 3, 5), 0)


def test_chamfer_distance():
    x = torch.randn(4, 6, 5)
    assert torch.allclose(chamfer_distance(x, x), torch.zeros(4))
    perm = torch.randperm(6)
    assert torch.allclose(chamfer_distance(x[:, perm], x), torch.zeros(4))
    within = torch.cat([torch.randperm(3), 3 + torch.randperm(3)])
    assert torch.allclose(chamfer_distance(x[:, within], x, views=2), torch.zeros(4), atol=1e-6)
    across = torch.tensor([3, 4, 5, 0, 1, 2])
    assert (chamfer_distance(x[:, across], x, views=2) > 0).all()


def _batch(m=3, f=5, a=2, n=16, seed=0):
    rng = np.random.default_rng(seed)
    obs = {
        k: rng.normal(size=(n, m, f)).astype(np.float32)
        for k in ("observations", "next_observations", "value_goals", "policy_goals", "subgoals")
    }
    return {
        **obs,
        "actions": rng.uniform(-1, 1, (n, a)).astype(np.float32),
        "rewards": -np.ones(n, np.float32),
        "masks": np.ones(n, np.float32),
    }


@pytest.mark.parametrize("generator", ["diffusion", "awr"])
def test_sgiql_updates_and_checkpoint_round_trip(generator):
    normalizer = ObsNormalizer(np.zeros(5), np.ones(5))
    config = SGIQLConfig(generator=generator, diffuser=SMALL_DIFFUSER, num_samples=8)
    agents = [ECSGIQL((3, 5), 2, normalizer, eit=SMALL_EIT, sgiql=config, seed=1) for _ in range(2)]
    for agent in agents:
        for k in range(2):
            metrics = agent.update(_batch(seed=k))
    assert all(np.isfinite(v) for v in metrics.values())
    for p, q in zip(agents[0].parameters(), agents[1].parameters(), strict=True):
        assert torch.equal(p, q)  # deterministic, including the diffuser's noise
    restored = ECSGIQL((3, 5), 2, ObsNormalizer(np.zeros(5), np.ones(5)), eit=SMALL_EIT, sgiql=config)
    restored.load_checkpoint(agents[0].checkpoint())
    obs = np.random.default_rng(0).normal(size=(2, 4, 5)).astype(np.float32)  # 4 entities: unseen M
    agents[0].reset_episode()
    restored.reset_episode()
    np.testing.assert_array_equal(agents[0].act(obs, obs[::-1]), restored.act(obs, obs[::-1]))


def test_combine_two_separately_trained_checkpoints():
    normalizer = ObsNormalizer(np.zeros(5), np.ones(5))
    low = ECIQL((3, 5), 2, normalizer, eit=SMALL_EIT, seed=3)
    diffuser_only = SGIQLConfig(diffuser=SMALL_DIFFUSER, train_agent=False, num_samples=4)
    high = ECSGIQL((3, 5), 2, normalizer, eit=SMALL_EIT, sgiql=diffuser_only, seed=4)
    before = [p.clone() for p in high.value.parameters()]
    high.update(_batch())
    assert all(torch.equal(p, q) for p, q in zip(before, high.value.parameters(), strict=True))
    agent = combine(low, high)
    obs = np.zeros((1, 3, 5), np.float32)
    agent.act(obs, obs)
    assert agent.last_selection["index"].shape == (1,)
    torch.testing.assert_close(
        agent.value(torch.zeros(1, 3, 5), torch.zeros(1, 3, 5)),
        low.value(torch.zeros(1, 3, 5), torch.zeros(1, 3, 5)),
    )
    other = ECSGIQL((3, 5), 2, ObsNormalizer(np.ones(5), np.ones(5)), eit=SMALL_EIT, sgiql=diffuser_only)
    with pytest.raises(ValueError, match="normalise observations differently"):
        combine(low, other)
    with pytest.raises(ValueError, match="diffuser-only run"):
        combine(high, high)
    assert combine(low, high, {"num_samples": 7}).sgiql.num_samples == 7


def test_partial_reset_of_a_larger_batch_starts_afresh():
    agent = _stubbed_agent(num_samples=4)
    obs = np.zeros((2, 2, 3), np.float32)
    agent.act(obs, obs)
    agent.reset_episode([3])  # a row the agent has not seen yet: everything restarts
    agent.act(np.zeros((4, 2, 3), np.float32), np.zeros((4, 2, 3), np.float32))
    assert agent.current_subgoals().shape == (4, 2, 3)
