"""The entity-centric agents: EC-IQL and EC-SGIQL (the paper's method) with its ablations.

- ``ECIQL``: GCIQL (V -> Q -> DDPG+BC actor -> Polyak, the same losses) on EIT networks over entity
  arrays (B, M, F). Any M works at test time; F must match.
- ``ECSGIQL``: EC-IQL plus a subgoal model trained on the same batches but independently (its own loss
  and optimiser, no gradients into the agent): the Subgoal Diffuser (``generator="diffusion"``) or the
  AWR ablation's deterministic EIT subgoal actor (``generator="awr"``). At test time every
  ``subgoal_interval`` steps a new subgoal is chosen by Algorithm 1 (``hecrl_agents.subgoals``), at most
  ``num_subgoals`` times, and the low-level policy acts toward it; then straight to the goal.

Ablations are switches of ``SGIQLConfig`` that can be changed at evaluation time:
Max Value ``use_filter=False``; Random Sample ``num_samples=1, use_filter=False``; AWR
``generator="awr"`` (a training choice); EC-IQL ``disable_subgoals=True``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import asdict, dataclass, field

import numpy as np
import torch

from hecrl_agents.acting import num_subgoals
from hecrl_agents.diffusion import DiffuserConfig, SubgoalDiffuser
from hecrl_agents.eit import EITActor, EITConfig, EITSubgoalActor, EITTwinQ, EITValue
from hecrl_agents.iql import FUSED_ADAM, GCIQL, IQLConfig, _step, to_floats
from hecrl_agents.networks import FlatEntityActor, FlatEntityTwinQ, FlatEntityValue
from hecrl_agents.normalizer import ObsNormalizer
from hecrl_agents.subgoals import chamfer_distance, select_subgoals

GENERATORS = ("diffusion", "awr")
AWR_LOSSES = ("mse", "chamfer")


@dataclass
class SGIQLConfig:
    """EC-SGIQL's subgoal model and test-time subgoal selection (defaults: PPP-Cube state)."""

    generator: str = "diffusion"
    """Subgoal model: diffusion (the paper's method) or awr (the AWR ablation: a deterministic EIT)."""
    train_agent: bool = True
    """Train V, Q and pi too; False trains only the diffuser (to combine with an EC-IQL checkpoint later)."""
    diffuser: DiffuserConfig = field(default_factory=DiffuserConfig)
    """Subgoal Diffuser architecture."""
    diffuser_lr: float = 3e-4
    """Adam learning rate of the subgoal model."""
    awr_loss: str = "mse"
    """AWR ablation: mse over ordered entities (states) or chamfer over unordered particles (images)."""
    num_samples: int = 256
    """N: diffusion candidates per subgoal selection (1 + use_filter=False: Random Sample)."""
    subgoal_interval: int = 25
    """T_sg: a new subgoal every this many steps."""
    reachability_threshold: float = -30.0
    """R: candidates with V(s, g~) below this are filtered out (value units, about -steps)."""
    num_subgoals: int | None = None
    """Subgoals per episode; afterwards the agent heads for the goal itself. None: from the evaluation
    env's episode limit (hecrl_agents.acting.subgoal_budget: 16 for 500 steps, 32 for 1000)."""
    use_filter: bool = True
    """Reachability filter and goal fallback (False: the Max Value ablation)."""
    disable_subgoals: bool = False
    """Always act toward the goal: EC-IQL from an EC-SGIQL checkpoint."""
    strict_ties: bool = False
    """The paper's tie rules (keep V(s, g~) > R; fall back when V(g~, g) <= V(s, g)) instead of the code's."""
    sample_seed: int = 0
    """Seeds the diffusion noise at test time: episode k draws from a stream of (sample_seed, k)."""

    def check(self) -> None:
        if self.generator not in GENERATORS:
            raise ValueError(f"generator={self.generator!r} is not one of {GENERATORS}")
        if self.awr_loss not in AWR_LOSSES:
            raise ValueError(f"awr_loss={self.awr_loss!r} is not one of {AWR_LOSSES}")
        for name in ("num_samples", "subgoal_interval"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.num_subgoals is not None and self.num_subgoals < 0:
            raise ValueError(f"num_subgoals must be >= 0, got {self.num_subgoals}")
        if self.sample_seed < 0:
            raise ValueError(f"sample_seed must be >= 0, got {self.sample_seed}")
        if not self.train_agent and self.generator == "awr":
            raise ValueError(
                "train_agent=False needs generator=diffusion (AWR weights come from the agent's V)"
            )


class ECIQL(GCIQL):
    """GCIQL on Entity Interaction Transformers: observations are entity arrays (M, F)."""

    def __init__(
        self,
        obs_shape: tuple[int, ...],
        action_dim: int,
        normalizer: ObsNormalizer,
        config: IQLConfig | None = None,
        seed: int = 0,
        eit: EITConfig | None = None,
    ):
        if len(obs_shape) != 2:
            raise ValueError(
                f"entity-centric agents need entity observations (M, F); got shape {tuple(obs_shape)}"
            )
        self.eit = eit or EITConfig()
        super().__init__(obs_shape, action_dim, normalizer, config, seed)

    @property
    def feature_dim(self) -> int:
        return self.obs_shape[-1]

    def _build_networks(self) -> None:
        f, a, m = self.feature_dim, self.action_dim, self.obs_shape[0]
        size = {"hidden": self.config.hidden_dim, "depth": self.config.num_layers}
        if self.eit.actor == "mlp":  # a diagnosis switch: GCIQL's policy network
            self.actor = FlatEntityActor(m, f, a, **size)
        else:
            self.actor = EITActor(f, a, self.eit)
        # value_networks, a diagnosis switch: GCIQL's V and / or Q in place of the EITs
        self.value = FlatEntityValue(m, f, **size) if self.eit.flat_value else EITValue(f, self.eit)
        self.critic = FlatEntityTwinQ(m, f, a, **size) if self.eit.flat_critic else EITTwinQ(f, a, self.eit)
        self._build_extra(f, {})

    def prepare(self, x) -> torch.Tensor:
        """Normalise entity arrays (B, M, F); M may differ from training, F may not."""
        if isinstance(x, np.ndarray):
            x = np.ascontiguousarray(x)
        x = torch.as_tensor(x, dtype=torch.float32, device=self.normalizer.mean.device)
        if x.ndim != 3 or x.shape[-1] != self.feature_dim:
            raise ValueError(
                f"entity observations of shape {tuple(x.shape)}; this agent needs (B, M, {self.feature_dim}) "
                f"(a batch axis first; any M): the entity dimension F={self.feature_dim} of its checkpoint"
            )
        return self.normalizer(x)

    def checkpoint(self) -> dict:
        out = super().checkpoint()
        out["eit"] = asdict(self.eit)
        return out


class ECSGIQL(ECIQL):
    """EC-IQL + a subgoal model composed at test time by Algorithm 1; see the module docstring."""

    def __init__(
        self,
        obs_shape: tuple[int, ...],
        action_dim: int,
        normalizer: ObsNormalizer,
        config: IQLConfig | None = None,
        seed: int = 0,
        eit: EITConfig | None = None,
        sgiql: SGIQLConfig | None = None,
    ):
        self.sgiql = sgiql or SGIQLConfig()
        self.sgiql.check()
        super().__init__(obs_shape, action_dim, normalizer, config, seed, eit)
        self._noise: torch.Generator | None = None  # the diffuser's training noise, on the agent's device
        self._noise_state: dict | None = None  # from a checkpoint, applied when the generator is made
        self.last_selection: dict = {}

    def _build_extra(self, feature_dim: int, size: dict) -> None:
        if self.sgiql.generator == "diffusion":
            self.subgoal_model = SubgoalDiffuser(feature_dim, self.sgiql.diffuser, views=self.eit.views)
        else:
            self.subgoal_model = EITSubgoalActor(feature_dim, self.eit)

    def _add_optimizers(self, lr: float) -> None:
        self.optimizers["subgoal_model"] = torch.optim.Adam(
            self.subgoal_model.parameters(), lr=self.sgiql.diffuser_lr, fused=FUSED_ADAM
        )
        if not self.sgiql.train_agent:
            for name in ("actor", "value", "critic"):
                del self.optimizers[name]

    # ----- training -----
    @property
    def LOSSES(self) -> tuple[str, ...]:  # noqa: N802 (the class attribute of GCIQL, per config here)
        agent = GCIQL.LOSSES if self.sgiql.train_agent else ()
        return (*agent, "diffusion" if self.sgiql.generator == "diffusion" else "awr")

    def update(self, batch: dict) -> dict[str, float]:
        if self.sgiql.train_agent:
            return super().update(batch)  # V, Q, pi, then _extra_update (the subgoal model), then Polyak
        return to_floats(self._extra_update(self._batch(batch)))

    def _extra_update(self, b: dict) -> dict[str, torch.Tensor]:
        s, g, sub = b["observations"], b["policy_goals"], b["subgoals"]
        model = self.subgoal_model
        if self.sgiql.generator == "diffusion":
            model._check(s, g)
            t, noise = model.draw_noise(sub, self.noise_generator(s.device))
            loss, stats = self.losses["diffusion"](s, sub, g, t, noise)
            prefix = "diffuser"
        else:
            loss, stats = self.losses["awr"](s, g, sub)
            prefix = "goal_actor"
        norm = _step(self.optimizers["subgoal_model"], loss, model.parameters(), self.config.grad_clip)
        return {**stats, f"{prefix}/grad_norm": norm}

    def _diffusion_loss(self, s, sub, g, t, noise):
        with self.autocast():
            loss = self.subgoal_model.loss_given_noise(s, sub, g, t, noise)
        return loss, {"diffuser/loss": loss.detach()}

    def _awr_loss(self, s, g, sub):
        cfg = self.config
        with self.autocast():
            with torch.no_grad():
                advantage = self.value(sub, g).float() - self.value(s, g).float()
                weight = torch.clamp(torch.exp(cfg.awr_beta * advantage), max=cfg.awr_max_weight)
            pred = self.subgoal_model(s, g).float()
        if self.sgiql.awr_loss == "chamfer":
            per_sample = chamfer_distance(pred, sub, self.eit.views)
            loss = (weight / cfg.awr_max_weight * per_sample).mean()
        elif cfg.awr_reference_broadcast:
            loss = weight.mean() * (pred - sub).square().mean()  # the reference's (B,1) x (B,) broadcast
        else:
            loss = (weight * (pred - sub).square().mean(dim=(1, 2))).mean()
        return loss, {"goal_actor/loss": loss.detach(), "goal_actor/weight_mean": weight.mean()}

    def noise_generator(self, device: torch.device) -> torch.Generator:
        """The seeded generator of the diffuser's training noise (saved in checkpoints: exact resume)."""
        if self._noise is None or self._noise.device.type != device.type:
            self._noise = torch.Generator(device).manual_seed(self.seed)
            saved = self._noise_state
            if saved is not None and saved["device"] == device.type:
                self._noise.set_state(saved["state"].cpu())
        return self._noise

    # ----- acting -----
    def _size_rows(self, size: int) -> None:
        super()._size_rows(size)
        self._count = np.zeros(size, dtype=np.int64)  # subgoals generated so far, per env row

    def _restart_rows(self, rows: np.ndarray, episodes: np.ndarray) -> None:
        super()._restart_rows(rows, episodes)
        self._count[rows] = 0

    @torch.no_grad()
    def propose_subgoals(self, s: torch.Tensor, g: torch.Tensor, rows=None) -> tuple[torch.Tensor, dict]:
        """One subgoal per row of normalised (s, g), (R, M, F): Algorithm 1 over N diffusion samples
        (one batched reverse chain and one batched value call), or the AWR model's output. The info
        dict holds the N candidates (R, N, M, F) and their values.

        Each env row draws its candidates from its own generator, seeded from (``sample_seed``, the row's
        episode number; ``rows``: the env rows, default 0..R-1), so an episode's subgoals do not depend on
        the other rows of the batch."""
        cfg = self.sgiql
        if cfg.generator == "awr":
            with self.autocast():
                return self.subgoal_model(s, g).float(), {}
        rows = self._acting_rows(len(s), None) if rows is None else np.asarray(rows)
        generators = self._row_generators(rows, cfg.sample_seed, s.device)
        n = cfg.num_samples
        fns = self.sampling
        candidates = self.subgoal_model.sample(s, g, n, generator=generators, denoise=fns["denoise"])
        if n == 1 and not cfg.use_filter:
            return candidates[:, 0], {"index": torch.zeros(len(s), dtype=torch.long, device=s.device)}
        flat = candidates.flatten(0, 1)  # (R N, M, F)
        s_rep, g_rep = s.repeat_interleave(n, dim=0), g.repeat_interleave(n, dim=0)
        values = fns["values"](torch.cat([flat, s_rep, s]), torch.cat([g_rep, flat, g]))
        r = len(s)
        goal_values = values[: r * n].view(r, n)
        reach_values = values[r * n : 2 * r * n].view(r, n)
        direct_values = values[2 * r * n :]
        chosen, info = select_subgoals(
            candidates,
            g,
            goal_values,
            reach_values,
            direct_values,
            cfg.reachability_threshold,
            cfg.use_filter,
            cfg.strict_ties,
        )
        info.update(
            candidates=candidates,
            goal_values=goal_values,
            reach_values=reach_values,
            direct_values=direct_values,
        )
        return chosen, info

    @property
    def sampling(self) -> dict:
        """The two networks subgoal selection calls, plain or compiled (``hecrl_agents.compiled``)."""
        return self.__dict__.get("_compiled_sampling") or {"denoise": self._denoise, "values": self._values}

    def _denoise(self, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        with self.autocast():
            return self.subgoal_model.denoiser(x, t).float()

    def _values(self, s: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        with self.autocast():
            return self.value(s, g).float()

    @torch.no_grad()
    def act(self, observation, goal, rows=None) -> np.ndarray:
        """pi(s, current subgoal); a new subgoal every ``subgoal_interval`` steps, ``num_subgoals`` in all.

        Per env row (``rows``: which rows the batch holds, default all); every row whose subgoal is due
        this step goes into one ``propose_subgoals`` call. ``last_selection`` then holds its diagnostics,
        ``rows`` being the env rows that got a generated subgoal."""
        cfg = self.sgiql
        s, g = self.prepare(observation), self.prepare(goal)
        rows = self._acting_rows(len(s), rows)
        t, count = self._t[rows], self._count[rows]
        index = torch.as_tensor(rows, device=s.device)
        subgoal = self._subgoal_rows(g)[index]
        refresh = np.flatnonzero(t % cfg.subgoal_interval == 0)
        self.last_selection = {}
        if len(refresh):
            use_goal = cfg.disable_subgoals | (count[refresh] >= num_subgoals(cfg.num_subgoals))
            subgoal[torch.as_tensor(refresh, device=s.device)] = g[torch.as_tensor(refresh, device=s.device)]
            generate = refresh[~use_goal]
            if len(generate):
                at = torch.as_tensor(generate, device=s.device)
                proposal, info = self.propose_subgoals(s[at], g[at], rows[generate])
                subgoal[at] = proposal
                self.last_selection = {"rows": rows[generate], **info}
            self._count[rows[refresh]] += 1
        self._subgoal[index] = subgoal
        self._t[rows] += 1
        with self.autocast():
            return self.actor(s, subgoal).float().cpu().numpy()

    def current_subgoals(self) -> np.ndarray | None:
        """The subgoals the agent is heading for, unnormalised to observation units (B, M, F)."""
        if self._subgoal is None:
            return None
        return self.normalizer.unnormalize(self._subgoal).cpu().numpy()

    # ----- checkpoints -----
    def checkpoint(self) -> dict:
        out = super().checkpoint()
        out["sgiql"] = asdict(self.sgiql)
        if self._noise is not None:
            out["noise_generator"] = {"device": self._noise.device.type, "state": self._noise.get_state()}
        else:
            out["noise_generator"] = self._noise_state
        return out

    def load_checkpoint(self, checkpoint: dict) -> None:
        super().load_checkpoint(checkpoint)
        self._noise, self._noise_state = None, checkpoint.get("noise_generator")


def combine(agent: ECIQL, subgoal_source: ECSGIQL, test_time: dict | None = None) -> ECSGIQL:
    """An EC-SGIQL from two separately trained checkpoints: the low level (V, Q, pi and the normaliser)
    of ``agent`` and the subgoal model (with its architecture) of ``subgoal_source``; ``test_time``
    overrides test-time ``SGIQLConfig`` fields. Both must see the same normalised space."""
    if isinstance(agent, ECSGIQL) and not agent.sgiql.train_agent:
        raise ValueError("the low-level checkpoint comes from a diffuser-only run (sgiql.train_agent=false)")
    if agent.feature_dim != subgoal_source.feature_dim:
        raise ValueError(
            f"entity features differ: agent F={agent.feature_dim}, "
            f"subgoal model F={subgoal_source.feature_dim}"
        )
    same_stats = torch.allclose(agent.normalizer.mean, subgoal_source.normalizer.mean) and torch.allclose(
        agent.normalizer.var, subgoal_source.normalizer.var
    )
    if not same_stats:
        raise ValueError(
            "the two checkpoints normalise observations differently (trained on different datasets?); "
            "subgoals of one would be meaningless to the other"
        )
    config = dataclasses.replace(subgoal_source.sgiql, train_agent=True, **(test_time or {}))
    if agent.eit.views != subgoal_source.eit.views:
        raise ValueError(f"views differ: agent {agent.eit.views}, subgoal model {subgoal_source.eit.views}")
    combined = ECSGIQL(
        agent.obs_shape,
        agent.action_dim,
        ObsNormalizer(agent.normalizer.mean.cpu(), agent.normalizer.var.cpu()),
        agent.config,
        eit=agent.eit,
        sgiql=config,
    )
    if config.generator == "awr":  # the AWR model is built from the EIT sizes: take the source's
        combined.subgoal_model = type(subgoal_source.subgoal_model)(agent.feature_dim, subgoal_source.eit)
    for name in ("actor", "value", "critic", "target_critic"):
        getattr(combined, name).load_state_dict(getattr(agent, name).state_dict())
    combined.subgoal_model.load_state_dict(subgoal_source.subgoal_model.state_dict())
    return combined.to(agent.normalizer.mean.device).eval()
