"""Goal-conditioned IQL (GCIQL) and HIQL on flat observations, as the reference implements them.

One update = V, then Q, then the actor (then HIQL's high level), then a Polyak step of the target
critics, each with its own Adam (lr 3e-4) and a global grad-norm clip of 20:

- V: expectile regression (tau = 0.9) toward min(target Q1, target Q2)(s, a, g_v);
- Q: both critics toward y = clip(r + gamma * mask * V(s', g_v), -100, 0), with the *just updated* V;
  the loss is the sum of the two MSEs;
- actor (DDPG+BC): -mean(Q1(s, pi(s, g), g)) / mean(|Q1|).detach() + alpha * mean((pi(s, g) - a)^2),
  Q1 frozen; GCIQL uses the policy goal g_pi, HIQL's low level the subgoal s_{min(i + K, t_g)};
- HIQL high level (AWR): ĝ = GoalActor(s, g_pi) regressed onto the subgoal with weights
  min(exp(beta * (V(s_sub, g_pi) - V(s, g_pi))), 100), beta = 3.

Observations are normalised (``ObsNormalizer``) and flattened inside the agent; batches are the
``GoalConditionedSampler``'s.
"""

from __future__ import annotations

import copy
from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np
import torch
from torch import nn

from hecrl_agents.acting import RowActing, num_subgoals
from hecrl_agents.networks import Actor, GoalActor, TwinQ, ValueNet
from hecrl_agents.normalizer import ObsNormalizer
from hecrl_agents.precision import resolve_precision

FUSED_ADAM = True  # one fused kernel per optimiser step (CPU and CUDA); same maths as the default Adam


@dataclass
class IQLConfig:
    """Hyperparameters shared by GCIQL and HIQL (defaults: the paper's, PPP-Cube state)."""

    lr: float = 3e-4
    """Adam learning rate of every network."""
    discount: float = 0.99
    """gamma."""
    expectile: float = 0.9
    """tau of the expectile value loss."""
    target_update_rate: float = 0.005
    """Polyak rate of the target critics."""
    alpha: float = 0.1
    """Weight of the behaviour-cloning term of DDPG+BC."""
    grad_clip: float = 20.0
    """Global gradient-norm clip per network."""
    awr_beta: float = 3.0
    """HIQL: inverse temperature of the high-level AWR weights."""
    awr_max_weight: float = 100.0
    """HIQL: AWR weights are clipped at this value."""
    awr_reference_broadcast: bool = False
    """HIQL: reproduce the reference's bug that turns the AWR loss into mean(w) * mean(loss)."""
    precision: Literal["auto", "bfloat16", "float32"] = "auto"
    """Matmul precision of the hidden layers: bfloat16 (autocast), float32, or auto (bfloat16 where the
    device computes it natively: AMX or AVX512-BF16 CPUs, CUDA; see hecrl_agents.precision)."""
    hidden_dim: int = 512
    """Width of every hidden layer."""
    num_layers: int = 4
    """Hidden layers per network."""
    subgoal_steps: int = 25
    """HIQL, test time: a new subgoal every this many steps (T_sg)."""
    num_subgoals: int | None = None
    """HIQL, test time: after this many subgoals the agent heads for the goal itself. None: from the
    evaluation env's episode limit (hecrl_agents.acting.subgoal_budget: 16 for 500 steps, 32 for 1000)."""


# HIQL's test-time subgoal schedule: hecrl-eval's --iql.* flags, free to change when a run resumes.
TEST_TIME_IQL = ("subgoal_steps", "num_subgoals")


def _step(optimizer: torch.optim.Optimizer, loss: torch.Tensor, params, clip: float) -> torch.Tensor:
    """Backward, clip and step; returns the gradient norm as a tensor (no host sync: read it later)."""
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    norm = torch.nn.utils.clip_grad_norm_(params, clip)
    optimizer.step()
    return norm.detach()


def to_floats(stats: dict[str, torch.Tensor]) -> dict[str, float]:
    """Scalar tensors -> floats with one device transfer (one sync per update on CUDA)."""
    values = torch.stack([v.detach().float().reshape(()) for v in stats.values()]).tolist()
    return dict(zip(stats, values, strict=True))


class GCIQL(RowActing, nn.Module):
    """Goal-conditioned IQL with a DDPG+BC actor, on flat (flattened) observations."""

    hierarchical = False

    def __init__(
        self,
        obs_shape: tuple[int, ...],
        action_dim: int,
        normalizer: ObsNormalizer,
        config: IQLConfig | None = None,
        seed: int = 0,
    ):
        super().__init__()
        self.config = config or IQLConfig()
        self.obs_shape = tuple(obs_shape)
        self.action_dim = action_dim
        self.normalizer = normalizer
        self.seed = seed
        with torch.random.fork_rng(devices=[]):  # seeded initialisation without touching the global RNG
            torch.manual_seed(seed)
            self._build_networks()
        self.target_critic = copy.deepcopy(self.critic).requires_grad_(False)
        lr = self.config.lr
        self.optimizers = {
            "actor": torch.optim.Adam(self.actor.parameters(), lr=lr, fused=FUSED_ADAM),
            "value": torch.optim.Adam(self.value.parameters(), lr=lr, fused=FUSED_ADAM),
            "critic": torch.optim.Adam(self.critic.parameters(), lr=lr, fused=FUSED_ADAM),
        }
        self._add_optimizers(lr)
        self.reset_episode()

    def _build_networks(self) -> None:
        """actor, value and critic (flat MLPs here; the entity-centric agents build EITs)."""
        obs_dim = int(np.prod(self.obs_shape))
        size = {"hidden": self.config.hidden_dim, "depth": self.config.num_layers}
        self.actor = Actor(obs_dim, obs_dim, self.action_dim, **size)
        self.value = ValueNet(obs_dim, obs_dim, **size)
        self.critic = TwinQ(obs_dim, obs_dim, self.action_dim, **size)
        self._build_extra(obs_dim, size)

    def _build_extra(self, obs_dim: int, size: dict) -> None:
        pass

    def _add_optimizers(self, lr: float) -> None:
        pass

    # ----- data -----
    def prepare(self, x) -> torch.Tensor:
        """Normalise and flatten observations (B, *obs_shape) -> (B, D)."""
        if isinstance(x, np.ndarray):
            x = np.ascontiguousarray(x)  # torch refuses negative strides (e.g. reversed views)
        x = torch.as_tensor(x, dtype=torch.float32, device=self.normalizer.mean.device)
        if tuple(x.shape[1:]) != self.obs_shape:
            raise ValueError(
                f"observations of shape {tuple(x.shape[1:])}; this agent was built for {self.obs_shape}"
            )
        return self.normalizer(x).flatten(1)

    def _batch(self, batch: dict) -> dict[str, torch.Tensor]:
        device = self.normalizer.mean.device
        out = {
            k: self.prepare(batch[k])
            for k in ("observations", "next_observations", "value_goals", "policy_goals", "subgoals")
        }
        for key in ("actions", "rewards", "masks"):
            out[key] = torch.as_tensor(batch[key], dtype=torch.float32, device=device)
        return out

    # ----- losses -----
    # Each loss is a pure function of tensors (no optimiser step, no RNG): ``self.losses`` holds them,
    # plain or wrapped by torch.compile (``hecrl_agents.compiled``); ``update`` steps the optimisers.
    LOSSES = ("value", "critic", "actor")

    def update(self, batch: dict) -> dict[str, float]:
        """One gradient step of every network on a sampler batch; returns scalar diagnostics."""
        cfg = self.config
        b = self._batch(batch)
        s, a, g_v = b["observations"], b["actions"], b["value_goals"]
        losses = self.losses
        stats: dict[str, torch.Tensor] = {}

        value_loss, out = losses["value"](s, a, g_v)
        stats["value/grad_norm"] = _step(
            self.optimizers["value"], value_loss, self.value.parameters(), cfg.grad_clip
        )
        stats.update(out)

        critic_loss, out = losses["critic"](s, a, g_v, b["next_observations"], b["rewards"], b["masks"])
        stats["critic/grad_norm"] = _step(
            self.optimizers["critic"], critic_loss, self.critic.parameters(), cfg.grad_clip
        )
        stats.update(out)

        actor_goal = b["subgoals"] if self.hierarchical else b["policy_goals"]
        self.critic.requires_grad_(False)  # Q1 is a fixed critic for the actor's loss
        try:
            actor_loss, out = losses["actor"](s, a, actor_goal)
        finally:
            self.critic.requires_grad_(True)
        stats["actor/grad_norm"] = _step(
            self.optimizers["actor"], actor_loss, self.actor.parameters(), cfg.grad_clip
        )
        stats.update(out)

        stats.update(self._extra_update(b))

        with torch.no_grad():
            rate = cfg.target_update_rate
            targets, online = list(self.target_critic.parameters()), list(self.critic.parameters())
            torch._foreach_mul_(targets, 1.0 - rate)
            torch._foreach_add_(targets, online, alpha=rate)
        return to_floats(stats)

    @property
    def losses(self) -> dict:
        """name -> loss function; the plain methods unless ``hecrl_agents.compiled.compile_agent`` ran."""
        compiled = self.__dict__.get("_compiled_losses")
        if compiled is not None:
            return compiled
        return {name: getattr(self, f"_{name}_loss") for name in self.LOSSES}

    def _value_loss(self, s, a, g_v):
        """Expectile regression of V(s, g_v) toward min of the target critics."""
        with self.autocast():
            with torch.no_grad():
                target_q = self.target_critic(s, a, g_v).min(dim=0).values
            v = self.value(s, g_v).float()
        u = target_q.float() - v
        loss = (torch.abs(self.config.expectile - (u < 0).float()) * u.square()).mean()
        v = v.detach()
        stats = {"value/loss": loss.detach(), "value/mean": v.mean(), "value/min": v.min()}
        return loss, {**stats, "value/max": v.max()}

    def _critic_loss(self, s, a, g_v, next_s, rewards, masks):
        """Both critics toward clip(r + gamma * mask * V(s', g_v)), V just updated; the sum of the MSEs."""
        cfg = self.config
        with self.autocast():  # a new autocast region: V's half-precision weight cache must not be stale
            with torch.no_grad():
                next_v = self.value(next_s, g_v).float()
                y = torch.clamp(rewards + cfg.discount * masks * next_v, -1.0 / (1.0 - cfg.discount), 0.0)
            q = self.critic(s, a, g_v).float()
        loss = (q - y).square().mean(dim=1).sum()
        return loss, {
            "critic/loss": loss.detach(),
            "critic/q_mean": q.detach().mean(),
            "critic/target_mean": y.mean(),
        }

    def _actor_loss(self, s, a, goal):
        """DDPG+BC against the frozen Q1 (the caller freezes the critic's parameters)."""
        with self.autocast():
            pi = self.actor(s, goal)
            q = self.critic.q1(s, pi, goal).float()
        pi = pi.float()
        q_term = -q.mean() / (q.abs().mean().detach() + 1e-6)
        bc = (pi - a).square().mean()
        loss = q_term + self.config.alpha * bc
        stats = {"actor/loss": loss.detach(), "actor/q_term": q_term.detach(), "actor/bc_mse": bc.detach()}
        return loss, stats

    def autocast(self):
        """bfloat16 matmuls where ``precision`` resolves to bfloat16 (faster on CPUs with AMX and on GPUs,
        slower on CPUs without native bfloat16); the output layers and all losses stay in float32."""
        device = self.normalizer.mean.device.type
        enabled = resolve_precision(self.config.precision, device) == "bfloat16"
        return torch.autocast(device, dtype=torch.bfloat16, enabled=enabled)

    def _extra_update(self, b: dict) -> dict[str, torch.Tensor]:
        return {}

    # ----- acting (reset_episode and the per-row state: hecrl_agents.acting) -----
    @torch.no_grad()
    def act(self, observation, goal, rows=None) -> np.ndarray:
        """Deterministic actions for a batch of (observation, goal) pairs, each (B, *obs_shape); ``rows``:
        the env rows they come from (default: all, in order; see ``reset_episode``)."""
        s, g = self.prepare(observation), self.prepare(goal)
        rows = self._acting_rows(len(s), rows)
        self._t[rows] += 1
        with self.autocast():
            return self.actor(s, g).float().cpu().numpy()

    @torch.no_grad()
    def values(self, observation, goal) -> np.ndarray:
        with self.autocast():
            return self.value(self.prepare(observation), self.prepare(goal)).float().cpu().numpy()

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        """Stable-Baselines3-style ``predict`` on a Dict observation with ``observation`` and ``goal`` keys.

        Accepts one observation or a batch (a leading axis); returns (action, None).
        """
        obs, goal = np.asarray(observation["observation"]), np.asarray(observation["goal"])
        single = obs.ndim == len(self.obs_shape)
        if episode_start is not None and np.any(episode_start):
            self.reset_episode(np.flatnonzero(np.atleast_1d(episode_start)))
        actions = self.act(obs[None] if single else obs, goal[None] if single else goal)
        return (actions[0] if single else actions), None

    # ----- checkpoints -----
    def checkpoint(self) -> dict:
        return {
            "agent": type(self).__name__,
            "config": asdict(self.config),
            "obs_shape": list(self.obs_shape),
            "action_dim": self.action_dim,
            "model": self.state_dict(),
            "optimizers": {name: opt.state_dict() for name, opt in self.optimizers.items()},
        }

    def load_checkpoint(self, checkpoint: dict) -> None:
        if tuple(checkpoint["obs_shape"]) != self.obs_shape or checkpoint["action_dim"] != self.action_dim:
            raise ValueError(
                f"checkpoint is for observations {tuple(checkpoint['obs_shape'])} and "
                f"{checkpoint['action_dim']}-D "
                f"actions; this agent has {self.obs_shape} and {self.action_dim}-D"
            )
        self.load_state_dict(checkpoint["model"])
        for name, state in checkpoint["optimizers"].items():
            self.optimizers[name].load_state_dict(state)


class HIQL(GCIQL):
    """HIQL: GCIQL's value learning, a low-level actor on subgoals and an AWR subgoal policy."""

    hierarchical = True

    def _build_extra(self, obs_dim: int, size: dict) -> None:
        self.goal_actor = GoalActor(obs_dim, obs_dim, **size)

    def _add_optimizers(self, lr: float) -> None:
        self.optimizers["goal_actor"] = torch.optim.Adam(
            self.goal_actor.parameters(), lr=lr, fused=FUSED_ADAM
        )

    LOSSES = (*GCIQL.LOSSES, "goal_actor")

    def _extra_update(self, b: dict) -> dict[str, torch.Tensor]:
        loss, stats = self.losses["goal_actor"](b["observations"], b["policy_goals"], b["subgoals"])
        stats["goal_actor/grad_norm"] = _step(
            self.optimizers["goal_actor"], loss, self.goal_actor.parameters(), self.config.grad_clip
        )
        return stats

    def _goal_actor_loss(self, s, g, sub):
        """AWR: the subgoal regression weighted by min(exp(beta * (V(sub, g) - V(s, g))), max)."""
        cfg = self.config
        with self.autocast():
            with torch.no_grad():
                advantage = self.value(sub, g).float() - self.value(s, g).float()
                weight = torch.clamp(torch.exp(cfg.awr_beta * advantage), max=cfg.awr_max_weight)
            per_sample = (self.goal_actor(s, g).float() - sub).square().mean(dim=-1)
        if cfg.awr_reference_broadcast:
            loss = weight.mean() * per_sample.mean()  # what the reference's (B,1) x (B,) broadcast computes
        else:
            loss = (weight * per_sample).mean()
        return loss, {"goal_actor/loss": loss.detach(), "goal_actor/weight_mean": weight.mean()}

    @torch.no_grad()
    def act(self, observation, goal, rows=None) -> np.ndarray:
        """Actions toward the current subgoal: a new one every ``subgoal_steps`` steps, then the goal.
        The schedule is kept per env row (``rows``: which rows the batch holds, default all)."""
        cfg = self.config
        s, g = self.prepare(observation), self.prepare(goal)
        rows = self._acting_rows(len(s), rows)
        index = torch.as_tensor(rows, device=s.device)
        t = self._t[rows]
        subgoal = self._subgoal_rows(g)[index]
        finished = t >= cfg.subgoal_steps * num_subgoals(cfg.num_subgoals)
        refresh = (t % cfg.subgoal_steps == 0) & ~finished
        with self.autocast():
            if refresh.any():  # one batched call for the rows whose subgoal is due
                due = torch.as_tensor(np.flatnonzero(refresh), device=s.device)
                subgoal[due] = self.goal_actor(s[due], g[due]).float()
            done = torch.as_tensor(finished, device=s.device)
            subgoal = torch.where(done[:, None], g, subgoal)  # after num_subgoals: the goal
            self._subgoal[index] = subgoal
            self._t[rows] += 1
            return self.actor(s, subgoal).float().cpu().numpy()

    def current_subgoals(self) -> np.ndarray | None:
        """The subgoals the agent is heading for, in observation units (B, *obs_shape)."""
        if self._subgoal is None:
            return None
        return self.normalizer.unnormalize(self._subgoal.view(-1, *self.obs_shape)).cpu().numpy()
