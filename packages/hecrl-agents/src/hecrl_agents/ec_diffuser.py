"""EC-Diffuser: entity-centric diffusion behaviour cloning over short state+action trajectories.

The baseline of the paper, as its own repository implements it (spec §6). A DDPM over a window of H
time slots; slot tau holds an action a_tau and the M entities of s_tau, and slot H-1 holds the goal
(``WindowSampler`` batches). Conditioning overwrites the entity part of slot 0 with the current state and
of slot H-1 with the goal (in x_t before the model sees it and after every reverse step); the action
parts, the intermediate states and the whole of slot 0's action are generated. The model predicts x_0
(not epsilon) and is trained with a weighted L1 loss (weight ``action_weight`` on slot 0's action, 1
elsewhere). At test time one reverse chain per env row gives the plan, and slot 0's action is executed
(MPC: replan every step). The EMA of the denoiser acts.

Tokens: per slot one action token and M entity tokens, attended over jointly ((M + 1) H tokens). The
entity tokens get no per-index embedding, so the denoiser is permutation-equivariant over the entities
and M may differ between training and acting (only the feature size F is fixed).
"""

from __future__ import annotations

import copy
from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np
import torch
from torch import nn

from hecrl_agents.acting import RowActing
from hecrl_agents.diffusion import AdaLNTransformer, CosineSchedule, row_noise, sinusoidal_embedding
from hecrl_agents.iql import FUSED_ADAM, to_floats
from hecrl_agents.precision import PRECISIONS, resolve_precision
from hecrl_data.episode_file import DatasetError
from hecrl_data.stats import FeatureStats, dataset_stats

OBS_KEY = "observations/observation"
_SAMPLE_SEED_OFFSET = 7919  # test-time noise stream differs from the training one of the same seed


@dataclass
class ECDiffuserConfig:
    """EC-Diffuser hyperparameters (defaults: the reference's base config with HECRL's H = 5, T = 10).

    The batch size is hecrl-train's ``batch_size`` (the presets: 64). The reference uses batch 32 with 2
    gradient-accumulation steps of mean losses: the same gradient as one batch of 64 with a mean loss."""

    horizon: int = 5
    """H: time slots of a window; H - 1 states, then the goal."""
    steps: int = 10
    """Denoising steps T of the DDPM (cosine schedule)."""
    embed_dim: int = 256
    """Token width d (the reference's projection_dim)."""
    heads: int = 8
    """Attention heads."""
    layers: int = 6
    """AdaLN transformer blocks."""
    hidden_dim: int = 256
    """Width of the action / entity projections and decoders."""
    lr: float = 8e-5
    """Adam learning rate (no weight decay, no gradient clipping, no schedule)."""
    action_weight: float = 10.0
    """L1 weight on slot 0's action dims (the executed action); every other element has weight 1."""
    ema_decay: float = 0.995
    """EMA decay of the acting denoiser."""
    ema_every: int = 10
    """The EMA is touched every this many updates."""
    ema_start: int = 2000
    """Before this update the EMA is a copy of the online weights (taken every ``ema_every`` updates)."""
    views: int = 1
    """Camera views of the entity tokens: M splits into equal halves with their own learned vector."""
    clip_denoised: bool = False
    """Clip the predicted x_0 to [-1, 1] during sampling (the reference: off)."""
    zero_init: bool = False
    """Zero-initialise the AdaLN maps (the reference's N(0, 0.02) re-init is the default)."""
    precision: Literal["auto", "bfloat16", "float32"] = "auto"
    """Matmul precision of the denoiser: bfloat16 (autocast), float32, or auto (bfloat16 where the device
    computes it natively, hecrl_agents.precision); losses stay in float32."""

    def __post_init__(self):
        if self.horizon < 2:
            raise ValueError(f"horizon={self.horizon}: EC-Diffuser needs >= 2 slots (the state and the goal)")
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision={self.precision!r}: expected one of {PRECISIONS}")
        if self.ema_every < 1:
            raise ValueError(f"ema_every must be >= 1, got {self.ema_every}")


def _mlp(in_dim: int, hidden: int, out_dim: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(in_dim, hidden), nn.GELU(), nn.Linear(hidden, out_dim))


class TrajectoryDenoiser(nn.Module):
    """x0-hat(x_t, t) for a window: actions (B, H, A) and entities (B, H, M, F) in, the same shapes out."""

    def __init__(self, feature_dim: int, action_dim: int, config: ECDiffuserConfig):
        super().__init__()
        d, hid = config.embed_dim, config.hidden_dim
        self.views = config.views
        self.embed_dim = d
        self.action_project = _mlp(action_dim, hid, d)
        self.action_type = nn.Parameter(0.02 * torch.randn(d))
        self.entity_project = _mlp(feature_dim, hid, d)
        self.entity_embedding = nn.Parameter(0.02 * torch.randn(config.views, d))
        self.time_mlp = _mlp(d, 4 * d, d)
        self.slot_embedding = nn.Parameter(0.02 * torch.randn(config.horizon, d))
        self.transformer = AdaLNTransformer(d, config.heads, config.layers, config.zero_init)
        self.action_decode = _mlp(d, hid, action_dim)
        self.entity_decode = _mlp(d, hid, feature_dim)

    def forward(self, actions: torch.Tensor, entities: torch.Tensor, t: torch.Tensor):
        b, h, m, _ = entities.shape
        d = self.embed_dim
        if m % self.views:
            raise ValueError(f"{m} entity tokens do not split into {self.views} equal views")
        tau = self.time_mlp(sinusoidal_embedding(t, d))  # (B, d)
        act = self.action_project(actions) + self.action_type  # (B, H, d): also the AdaLN conditioning
        ent = self.entity_project(entities).view(b, h, self.views, m // self.views, d)
        ent = (ent + self.entity_embedding[None, None, :, None]).view(b, h, m, d)
        tokens = torch.cat([act[:, :, None], ent], dim=2) + (
            tau[:, None, None] + self.slot_embedding[:, None]
        )
        cond = (act + tau[:, None])[:, :, None].expand(b, h, m + 1, d)  # one vector per slot, all its tokens
        out = self.transformer(tokens.reshape(b, h * (m + 1), d), cond.reshape(b, h * (m + 1), d))
        out = out.view(b, h, m + 1, d)
        return self.action_decode(out[:, :, 0]), self.entity_decode(out[:, :, 1:])


def window_stats(observations: np.ndarray, actions: np.ndarray) -> dict[str, np.ndarray]:
    """Per-feature min / max of entity frames (N, M, F), pooled over entities, and per action dim."""
    observations = np.asarray(observations, dtype=np.float32)
    actions = np.asarray(actions, dtype=np.float32)
    flat = observations.reshape(-1, observations.shape[-1])
    return {
        "obs_min": flat.min(0),
        "obs_max": flat.max(0),
        "action_min": actions.min(0),
        "action_max": actions.max(0),
    }


def window_limits(observations: FeatureStats, actions: FeatureStats) -> dict[str, np.ndarray]:
    """``window_stats`` from streamed statistics (``hecrl_data.stats``) of the observations and actions."""
    return {
        "obs_min": observations.minimum.astype(np.float32),
        "obs_max": observations.maximum.astype(np.float32),
        "action_min": actions.minimum.astype(np.float32),
        "action_max": actions.maximum.astype(np.float32),
    }


def _limits(low, high, name: str, size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Min-max limits with constant dims widened by +-1 (the reference's 'safe' limits normaliser)."""
    low = torch.as_tensor(np.asarray(low, dtype=np.float32).copy())
    high = torch.as_tensor(np.asarray(high, dtype=np.float32).copy())
    if low.shape != (size,) or high.shape != (size,):
        raise ValueError(
            f"stats for {name}: min {tuple(low.shape)} and max {tuple(high.shape)}, expected ({size},)"
        )
    constant = high <= low
    return torch.where(constant, low - 1, low), torch.where(constant, high + 1, high)


class ECDiffuser(RowActing, nn.Module):
    """The EC-Diffuser agent: ``update`` on ``WindowSampler`` batches, ``act`` / ``predict`` by MPC."""

    def __init__(
        self,
        obs_shape: tuple[int, ...],
        action_dim: int,
        stats: dict,
        config: ECDiffuserConfig | None = None,
        seed: int = 0,
    ):
        super().__init__()
        self.config = config or ECDiffuserConfig()
        if len(obs_shape) != 2:
            raise ValueError(f"obs_shape={tuple(obs_shape)}: EC-Diffuser needs entity observations (M, F)")
        self.obs_shape = tuple(int(n) for n in obs_shape)
        self.feature_dim = self.obs_shape[1]
        self.action_dim = int(action_dim)
        self.seed = seed
        obs_low, obs_high = _limits(stats["obs_min"], stats["obs_max"], "observations", self.feature_dim)
        act_low, act_high = _limits(stats["action_min"], stats["action_max"], "actions", self.action_dim)
        for name, value in [
            ("obs_low", obs_low),
            ("obs_high", obs_high),
            ("action_low", act_low),
            ("action_high", act_high),
        ]:
            self.register_buffer(name, value)
        with torch.random.fork_rng(devices=[]):  # seeded initialisation without touching the global RNG
            torch.manual_seed(seed)
            self.denoiser = TrajectoryDenoiser(self.feature_dim, self.action_dim, self.config)
        self.ema = copy.deepcopy(self.denoiser).requires_grad_(False)
        self.schedule = CosineSchedule(self.config.steps)
        self.optimizers = {
            "denoiser": torch.optim.Adam(self.denoiser.parameters(), lr=self.config.lr, fused=FUSED_ADAM)
        }
        self.num_updates = 0
        self._train_rng: torch.Generator | None = None
        self._train_rng_state: dict | None = None  # from a checkpoint, applied when the generator is made

    @classmethod
    def from_dataset(
        cls, dataset, config: ECDiffuserConfig | None = None, seed: int = 0, observation_key=OBS_KEY
    ):
        """An agent sized for ``dataset`` with normalisation limits from its train split (streamed)."""
        spec = dataset.keys().get(observation_key)
        if spec is None:
            raise DatasetError(f"{dataset.root}: no key {observation_key!r}; it has {sorted(dataset.keys())}")
        shape = tuple(spec["shape"])
        if len(shape) != 2:
            raise ValueError(
                f"{observation_key!r} frames are {shape}; EC-Diffuser needs entity frames (M, F)"
            )
        stats = window_limits(dataset_stats(dataset, observation_key), dataset_stats(dataset, "actions"))
        return cls(shape, dataset.keys()["actions"]["shape"][0], stats, config, seed)

    # ----- data -----
    @property
    def device(self) -> torch.device:
        return self.obs_low.device

    def _tensor(self, x) -> torch.Tensor:
        if isinstance(x, np.ndarray):
            x = np.ascontiguousarray(x)
        return torch.as_tensor(x, dtype=torch.float32, device=self.device)

    def normalise_observations(self, x, slots: bool = False) -> torch.Tensor:
        """(B, M, F), or (B, H, M, F) with ``slots``, mapped to [-1, 1] per feature."""
        x = self._tensor(x)
        ndim = 4 if slots else 3
        if x.ndim != ndim or x.shape[-1] != self.feature_dim:
            expected = "(B, H, M, F)" if slots else "(B, M, F)"
            raise ValueError(
                f"observations of shape {tuple(x.shape)}; this agent needs {expected} entity arrays with "
                f"F = {self.feature_dim} features (trained on {self.obs_shape}; M may differ, F may not)"
            )
        return 2 * (x - self.obs_low) / (self.obs_high - self.obs_low) - 1

    def normalise_actions(self, a) -> torch.Tensor:
        return 2 * (self._tensor(a) - self.action_low) / (self.action_high - self.action_low) - 1

    def unnormalise_actions(self, a: torch.Tensor) -> torch.Tensor:
        return (a + 1) / 2 * (self.action_high - self.action_low) + self.action_low

    def autocast(self):
        """bfloat16 matmuls where ``precision`` resolves to bfloat16; attention runs in float32."""
        enabled = resolve_precision(self.config.precision, self.device) == "bfloat16"
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=enabled)

    def _generator(self, kind: str) -> torch.Generator:
        """The training-noise generator on the agent's device (made on first use; test-time noise comes
        from one generator per episode, ``hecrl_agents.acting``)."""
        if kind != "train":
            raise ValueError(f"kind={kind!r}: only the training noise has a shared generator")
        gen = self._train_rng
        if gen is None or gen.device.type != self.device.type:
            gen = torch.Generator(self.device).manual_seed(self.seed + self.num_updates)
            saved = self._train_rng_state
            if saved is not None and saved["device"] == self.device.type:
                gen.set_state(saved["state"].cpu())  # a map_location may have moved it
            self._train_rng_state = None
            self._train_rng = gen
        return gen

    @staticmethod
    def _condition(entities: torch.Tensor, state: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """Slot 0's entities <- the state, slot H-1's <- the goal (actions untouched)."""
        return torch.cat([state[:, None], entities[:, 1:-1], goal[:, None]], dim=1)

    # ----- training -----
    def update(self, batch: dict) -> dict[str, float]:
        """One Adam step of the denoiser on a ``WindowSampler`` batch, then the EMA schedule.

        The goal is read from the observations' last slot (``batch["goals"]`` is the same frame)."""
        cfg = self.config
        x_ent = self.normalise_observations(batch["observations"], slots=True)  # slot H-1 is the goal
        x_act = self.normalise_actions(batch["actions"])
        b, h, m, f = x_ent.shape
        if h != cfg.horizon or tuple(x_act.shape) != (b, h, self.action_dim):
            raise ValueError(
                f"batch of observations {tuple(x_ent.shape)} and actions {tuple(x_act.shape)}; expected "
                f"(B, {cfg.horizon}, M, {self.feature_dim}) and (B, {cfg.horizon}, {self.action_dim})"
            )
        gen = self._generator("train")
        t = torch.randint(0, self.schedule.steps, (b,), device=self.device, generator=gen)
        noise_act = torch.randn(x_act.shape, device=self.device, generator=gen)
        noise_ent = torch.randn(x_ent.shape, device=self.device, generator=gen)
        loss, stats = self.losses["denoiser"](x_act, x_ent, t, noise_act, noise_ent)

        opt = self.optimizers["denoiser"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        grads = [p.grad for p in self.denoiser.parameters() if p.grad is not None]
        stats["grad_norm"] = torch.nn.utils.get_total_norm(grads)
        opt.step()
        self._ema_step()
        return to_floats(stats)

    LOSSES = ("denoiser",)

    @property
    def losses(self) -> dict:
        """name -> loss function; the plain method unless ``hecrl_agents.compiled.compile_agent`` ran."""
        return self.__dict__.get("_compiled_losses") or {"denoiser": self._denoiser_loss}

    def _denoiser_loss(self, x_act, x_ent, t, noise_act, noise_ent):
        """The weighted L1 x0 loss of one batch given its random inputs (a pure function)."""
        cfg, sch = self.config, self.schedule
        b, h, m, f = x_ent.shape
        state, goal = x_ent[:, 0], x_ent[:, -1]
        keep, mix = sch.sqrt_abar[t], sch.sqrt_one_minus_abar[t]
        noisy_act = keep[:, None, None] * x_act + mix[:, None, None] * noise_act
        noisy_ent = keep[:, None, None, None] * x_ent + mix[:, None, None, None] * noise_ent
        noisy_ent = self._condition(noisy_ent, state, goal)
        with self.autocast():
            pred_act, pred_ent = self.denoiser(noisy_act, noisy_ent, t)
        pred_ent = self._condition(pred_ent.float(), state, goal)  # conditioned slots: zero error
        err_act = (pred_act.float() - x_act).abs()
        err_ent = (pred_ent - x_ent).abs()
        weighted_act = err_act.sum() + (cfg.action_weight - 1.0) * err_act[:, 0].sum()
        loss = (weighted_act + err_ent.sum()) / (b * h * (self.action_dim + m * f))
        stats = {"loss": loss.detach(), "loss/action0_l1": err_act[:, 0].detach().mean()}
        stats["loss/entities_l1"] = err_ent[:, 1:-1].detach().mean() if h > 2 else loss.new_zeros(())
        return loss, stats

    @torch.no_grad()
    def _ema_step(self) -> None:
        """The reference's schedule: every ``ema_every`` updates, copy (before ``ema_start``) or average."""
        cfg = self.config
        if self.num_updates % cfg.ema_every == 0:
            ema, online = list(self.ema.parameters()), list(self.denoiser.parameters())
            if self.num_updates < cfg.ema_start:
                torch._foreach_copy_(ema, online)
            else:
                torch._foreach_lerp_(ema, online, 1.0 - cfg.ema_decay)
        self.num_updates += 1

    # ----- acting (reset_episode and the per-row state: hecrl_agents.acting) -----
    @torch.no_grad()
    def plan(
        self, observation, goal, model: nn.Module | None = None, rows=None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One reverse chain per row: normalised actions (B, H, A) and entities (B, H, M, F). Each env row
        (``rows``, default all) draws its noise from its episode's own generator (seed + 7919, episode)."""
        state, goal = self.normalise_observations(observation), self.normalise_observations(goal)
        if state.shape != goal.shape:
            raise ValueError(f"observation {tuple(state.shape)} and goal {tuple(goal.shape)} differ in shape")
        model = self.ema if model is None else model
        sch, cfg = self.schedule, self.config
        b, m, f = state.shape
        rows = self._acting_rows(b, rows)
        gen = self._row_generators(rows, self.seed + _SAMPLE_SEED_OFFSET, self.device)
        self._t[rows] += 1
        act_shape, ent_shape = (cfg.horizon, self.action_dim), (cfg.horizon, m, f)
        act = row_noise(gen, b, act_shape, self.device)
        ent = row_noise(gen, b, ent_shape, self.device)
        ent = self._condition(ent, state, goal)
        for step in reversed(range(sch.steps)):
            t = torch.full((b,), step, device=self.device, dtype=torch.long)
            with self.autocast():
                x0_act, x0_ent = model(act, ent, t)
            x0_act, x0_ent = x0_act.float(), x0_ent.float()
            if cfg.clip_denoised:
                x0_act, x0_ent = x0_act.clamp(-1, 1), x0_ent.clamp(-1, 1)
            c0, ct = sch.posterior_mean_coef_x0[step], sch.posterior_mean_coef_xt[step]
            act, ent = c0 * x0_act + ct * act, c0 * x0_ent + ct * ent
            if step > 0:
                std = sch.posterior_std[step]
                act = act + std * row_noise(gen, b, act_shape, self.device)
                ent = ent + std * row_noise(gen, b, ent_shape, self.device)
            ent = self._condition(ent, state, goal)
        return act, ent

    @torch.no_grad()
    def act(self, observation, goal, rows=None) -> np.ndarray:
        """Slot 0's action of a fresh plan per row of (observation, goal), each (B, M, F): clipped to
        [-1, 1] in normalised space (the reference), unnormalised, then clipped to the [-1, 1] action box.
        ``rows``: the env rows of the batch (default all; see ``reset_episode``)."""
        actions, _ = self.plan(observation, goal, rows=rows)
        executed = self.unnormalise_actions(actions[:, 0].clamp(-1, 1)).clamp(-1, 1)
        return executed.cpu().numpy()

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        """Stable-Baselines3-style ``predict`` on a Dict observation with ``observation`` and ``goal`` keys.

        Accepts one observation (M, F) or a batch; returns (action, None). Sampling is stochastic but
        seeded, whatever ``deterministic`` says.
        """
        obs, goal = np.asarray(observation["observation"]), np.asarray(observation["goal"])
        single = obs.ndim == 2
        if episode_start is not None and np.any(episode_start):
            self.reset_episode(np.flatnonzero(np.atleast_1d(episode_start)))
        actions = self.act(obs[None] if single else obs, goal[None] if single else goal)
        return (actions[0] if single else actions), None

    # ----- checkpoints -----
    def checkpoint(self) -> dict:
        gen = self._train_rng
        if gen is not None:
            train_rng = {"device": gen.device.type, "state": gen.get_state()}
        else:
            train_rng = self._train_rng_state
        return {
            "agent": type(self).__name__,
            "ecd_config": asdict(self.config),  # "config" is the run's TrainConfig in hecrl-train files
            "obs_shape": list(self.obs_shape),
            "action_dim": self.action_dim,
            "seed": self.seed,
            "model": self.state_dict(),
            "optimizers": {name: opt.state_dict() for name, opt in self.optimizers.items()},
            "num_updates": self.num_updates,
            "train_rng": train_rng,
        }

    def load_checkpoint(self, checkpoint: dict) -> None:
        """Weights, EMA, normalisation limits, optimiser, update count and the training-noise state."""
        shape, action_dim = tuple(checkpoint["obs_shape"]), checkpoint["action_dim"]
        if shape[-1] != self.feature_dim or action_dim != self.action_dim:
            raise ValueError(
                f"checkpoint is for observations {shape} and {action_dim}-D actions; this agent has "
                f"{self.obs_shape} and {self.action_dim}-D (the feature size F and A must match)"
            )
        horizon = checkpoint["ecd_config"]["horizon"]
        if horizon != self.config.horizon:
            raise ValueError(f"checkpoint horizon {horizon} != this agent's {self.config.horizon}")
        self.load_state_dict(checkpoint["model"])
        for name, state in checkpoint["optimizers"].items():
            self.optimizers[name].load_state_dict(state)
        self.num_updates = int(checkpoint["num_updates"])
        self.seed = int(checkpoint.get("seed", self.seed))  # the test-time noise stream follows the seed
        self._train_rng, self._train_rng_state = None, checkpoint.get("train_rng")
        self.reset_episode()
