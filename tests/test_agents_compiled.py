"""torch.compile of the agents (hecrl_agents.compiled): the same numbers as plain eager for every agent
and for subgoal selection, eager fallback on a compiler failure, unchanged checkpoints, the auto rule.

The agreement tests trace every loss through dynamo and AOTAutograd (the "aot_eager" backend: the same
graphs, partitioned forward / backward, without inductor's code generation, which takes minutes per agent
on a 2-core CPU) in bfloat16 autocast; the compiled path uses its own attention formulation, so they
compare two different computations within bfloat16 tolerance. Inductor itself is checked on the EIT
attention here and on every agent in the slow tests.
"""

import warnings

import numpy as np
import pytest
import torch
from test_agents_iql import fake_batch

from hecrl_agents.compiled import AUTO_MIN_UPDATES, compile_agent, should_compile, uncompile_agent
from hecrl_agents.diffusion import DiffuserConfig
from hecrl_agents.ec_agents import ECIQL, ECSGIQL, SGIQLConfig
from hecrl_agents.ec_diffuser import ECDiffuser, ECDiffuserConfig
from hecrl_agents.eit import EITConfig, EntityAttention
from hecrl_agents.iql import GCIQL, HIQL, IQLConfig
from hecrl_agents.normalizer import ObsNormalizer

SHAPE, ACTIONS, B = (3, 5), 4, 32
SMALL_EIT = EITConfig(embed_dim=16, heads=4, hidden_dim=32)
SMALL_DIFFUSER = DiffuserConfig(embed_dim=16, heads=4, layers=2, hidden_dim=32)
LR = 3e-4


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def build(name: str, precision: str = "bfloat16"):
    normalizer = ObsNormalizer(np.zeros(SHAPE[-1]), np.ones(SHAPE[-1]))
    iql = IQLConfig(precision=precision, hidden_dim=32, num_layers=2)
    if name == "gciql":
        return GCIQL(SHAPE, ACTIONS, normalizer, iql)
    if name == "hiql":
        return HIQL(SHAPE, ACTIONS, normalizer, iql)
    if name == "ec-iql":
        return ECIQL(SHAPE, ACTIONS, normalizer, iql, eit=SMALL_EIT)
    if name == "ec-diffuser":
        stats = {
            "obs_min": -np.ones(5),
            "obs_max": np.ones(5),
            "action_min": -np.ones(4),
            "action_max": np.ones(4),
        }
        config = ECDiffuserConfig(
            horizon=3, embed_dim=16, hidden_dim=32, heads=4, layers=2, precision=precision
        )
        return ECDiffuser(SHAPE, ACTIONS, stats, config)
    generator = "awr" if name == "ec-sgiql-awr" else "diffusion"
    sgiql = SGIQLConfig(generator=generator, diffuser=SMALL_DIFFUSER, num_samples=8)
    return ECSGIQL(SHAPE, ACTIONS, normalizer, iql, eit=SMALL_EIT, sgiql=sgiql)


def batch(name: str, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    if name == "ec-diffuser":
        return {
            "observations": rng.uniform(-1, 1, (B, 3, *SHAPE)).astype(np.float32),
            "actions": rng.uniform(-1, 1, (B, 3, ACTIONS)).astype(np.float32),
        }

    return fake_batch(rng, b=B, shape=SHAPE, action_dim=ACTIONS)  # the IQL tests' random batch


def assert_same_training(plain, compiled, name: str, updates: int = 3) -> None:
    """Metrics of every update and the parameters after ``updates`` agree within bfloat16 tolerance."""
    start = [p.detach().clone() for p in plain.parameters()]
    for k in range(updates):
        m_plain, m_compiled = plain.update(batch(name, k)), compiled.update(batch(name, k))
        assert m_plain.keys() == m_compiled.keys()
        for key, value in m_plain.items():
            assert m_compiled[key] == pytest.approx(value, rel=3e-2, abs=2e-3), (k, key)
    params = zip(start, plain.parameters(), compiled.parameters(), strict=True)
    moved_plain, moved_compiled = [], []
    for p0, p1, p2 in params:
        # Adam moves every weight by about lr per step whatever the gradient's size, so a sign that
        # bfloat16 rounding flips shows up at that scale: bounded by 2 lr per update, and rare
        assert float((p1 - p2).abs().max()) <= 2 * LR * updates + 1e-6
        moved_plain.append((p1 - p0).flatten())
        moved_compiled.append((p2 - p0).flatten())
    a, b = torch.cat(moved_plain), torch.cat(moved_compiled)
    assert float(torch.nn.functional.cosine_similarity(a, b, dim=0)) > 0.97


AGENT_NAMES = ("gciql", "hiql", "ec-iql", "ec-sgiql", "ec-sgiql-awr", "ec-diffuser")


# EC-SGIQL's update runs EC-IQL's own V, Q and pi losses before its subgoal model's (ECSGIQL.update calls
# ECIQL's), so its case traces those three too; EC-IQL alone (about 40 s of tracing) runs with -m slow.
DEFAULT_RUN = [pytest.param(n, marks=pytest.mark.slow) if n == "ec-iql" else n for n in AGENT_NAMES]


@pytest.mark.parametrize("name", DEFAULT_RUN)
def test_compiled_updates_match_eager(name):
    plain, compiled = build(name), build(name)
    compile_agent(compiled, backend="aot_eager")
    assert_same_training(plain, compiled, name)
    failures = [f for f in compiled._compiled_losses.values() if f.failure is not None]
    assert not failures, [str(f.failure) for f in failures]  # really compiled, no silent fallback


def test_compiled_subgoal_selection_matches_eager():
    plain, compiled = build("ec-sgiql"), build("ec-sgiql")
    compile_agent(compiled, backend="aot_eager")
    rng = np.random.default_rng(3)
    s = plain.prepare(rng.normal(size=(2, *SHAPE)).astype(np.float32))
    g = plain.prepare(rng.normal(size=(2, *SHAPE)).astype(np.float32))
    chosen_plain, info_plain = plain.propose_subgoals(s, g)
    chosen_compiled, info_compiled = compiled.propose_subgoals(s, g)
    for key in ("goal_values", "reach_values", "direct_values"):
        torch.testing.assert_close(info_compiled[key], info_plain[key], rtol=2e-2, atol=2e-2)
    torch.testing.assert_close(chosen_compiled, chosen_plain, rtol=2e-2, atol=2e-2)
    assert all(f.failure is None for f in compiled._compiled_sampling.values())
    # a second batch of rows: a new shape (dynamic after the first change) gives the same as eager
    chosen_plain, _ = plain.propose_subgoals(s[:1], g[:1])
    chosen_compiled, _ = compiled.propose_subgoals(s[:1], g[:1])
    torch.testing.assert_close(chosen_compiled, chosen_plain, rtol=2e-2, atol=2e-2)


def test_inductor_attention_matches_eager_forward_and_backward():
    """Inductor's code for the compiled small-set attention (4 entities, and the diffuser's 12 tokens)
    against the eager head-sum / fused-kernel paths, in float32 with peaked softmaxes (so that the scale of
    the scores matters; bfloat16 rounding is covered by the agent tests above)."""
    torch.manual_seed(0)
    attention = EntityAttention(16, 4)
    with torch.no_grad():
        attention.q.weight.mul_(10)
        attention.kv.weight.mul_(10)
    compiled = torch.compile(attention, dynamic=False)
    for n, m in ((4, 4), (12, 12)):
        x = torch.randn(8, n, 16, requires_grad=True)
        context = torch.randn(8, m, 16, requires_grad=True)
        outputs = [f(x, context) for f in (attention, compiled)]
        grads = [torch.autograd.grad(out.square().sum(), (x, context)) for out in outputs]
        torch.testing.assert_close(outputs[1], outputs[0], rtol=1e-4, atol=1e-4)
        for a, b in zip(grads[1], grads[0], strict=True):
            torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-4 * float(b.abs().max()))


def broken_backend(gm, example_inputs):
    raise RuntimeError("no C++ compiler on this machine")


def test_compile_failure_falls_back_to_eager_with_a_warning():
    plain, compiled = build("ec-iql"), build("ec-iql")
    compile_agent(compiled, backend=broken_backend)
    with pytest.warns(
        RuntimeWarning,
        match="failed for the value loss .BackendCompilerFailed <- RuntimeError: no C.. compiler",
    ):
        m_compiled = compiled.update(batch("ec-iql", 0))
    assert m_compiled == plain.update(batch("ec-iql", 0))  # eager from the failure on: identical
    assert all(f.failure is not None for f in compiled._compiled_losses.values())
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # each loss warned once; now silent
        assert compiled.update(batch("ec-iql", 1)) == plain.update(batch("ec-iql", 1))


def test_a_genuine_error_is_not_swallowed_by_the_fallback():
    agent = build("ec-sgiql")
    compile_agent(agent, backend="aot_eager")
    wrong = batch("ec-sgiql", 0)
    wrong["subgoals"] = wrong["subgoals"][:, :2]  # fewer entities than the state
    with pytest.raises(RuntimeError, match="stack expects each tensor to be equal size"):  # eager's error
        agent.update(wrong)
    assert agent._compiled_losses["diffusion"].failure is None  # not mistaken for a compiler failure


def test_compiling_keeps_checkpoints_and_can_be_undone():
    agent = build("ec-sgiql")
    keys = list(agent.state_dict())
    compile_agent(agent, backend="aot_eager")
    assert list(agent.state_dict()) == keys
    other = build("ec-sgiql")
    other.load_checkpoint(agent.checkpoint())
    uncompile_agent(agent)
    assert agent.losses["value"].__func__ is ECSGIQL._value_loss


def test_auto_compiles_long_runs_only():
    assert should_compile("auto", AUTO_MIN_UPDATES) and not should_compile("auto", AUTO_MIN_UPDATES - 1)
    assert should_compile("auto", AUTO_MIN_UPDATES, "ec-iql") and should_compile("auto", 10**7, "ec-sgiql")
    assert not should_compile("auto", 10**7, "gciql")  # flat agents: compiling measured no faster
    assert should_compile("on", 1, "gciql")
    assert should_compile("on", 1) and not should_compile("off", 10**9)
    assert should_compile("True", 1) and not should_compile(False, 10**9)  # configs saved as bools
    with pytest.raises(ValueError, match="compile='fast': expected one of"):
        should_compile("fast", 10)


@pytest.mark.slow
@pytest.mark.parametrize("name", AGENT_NAMES)
def test_inductor_updates_match_eager(name):
    plain, compiled = build(name), build(name)
    compile_agent(compiled)
    assert_same_training(plain, compiled, name, updates=2)
    assert all(f.failure is None for f in compiled._compiled_losses.values())
