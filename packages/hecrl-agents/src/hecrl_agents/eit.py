"""Entity Interaction Transformer (EIT): the entity-centric actor, value, critics and AWR subgoal model.

Every network reads sets of entities: a state s and a goal g of shape (B, M, F) (M entities of F
features; the agent is one of them). Tokens carry no index embedding, so V, Q and pi are invariant and
the subgoal model is equivariant under a permutation of the entities, and one set of weights serves any
M: an agent trained on 3 cubes runs unchanged on 1..6. With several camera views (image particles)
the tokens are split into equal consecutive groups, one per view, and a learned vector per view is
added (view 0 first).

Layer order (V and pi): proj -> Self -> Cross(goal) -> Self -> Agg (a learned query token attends over
the entities) -> LayerNorm -> MLP head. Q conditions every block on the action by AdaLN (shift, scale
and gate from an action embedding; zero-initialised, so Q starts constant); ``critic_action='token'``
makes the action one more token instead, ``'head'`` feeds it to Q's head beside V's (s, g) summary
(neither is the paper's). See docs/agents.md.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from hecrl_agents.networks import Float32Linear

EXPLICIT_PARTICLE_FEATURES = 6  # DLP: x, y, scale_x, scale_y, depth, transparency
SMALL_ATTENTION = 64  # queries x keys up to which EntityAttention avoids the fused kernel (eager)
SMALL_ATTENTION_COMPILED = 256  # the same under torch.compile (products summed per head)
PACK = 4  # samples packed into one sequence for the fused kernel (see EntityAttention)


@dataclass
class EITConfig:
    """Sizes of the EIT networks (defaults: the paper's)."""

    embed_dim: int = 64
    """Token width d."""
    heads: int = 8
    """Attention heads (head width d / heads)."""
    hidden_dim: int = 256
    """Width H of the projections, block MLPs and heads."""
    views: int = 1
    """Camera views the entity tokens come from (2 for two-view DLP particles); learned view vectors."""
    particle_split: bool = False
    """Image particles: project the 6 explicit and the remaining visual features separately (d/2 each)."""
    critic_init: Literal["zero", "open"] = "zero"
    """Q's AdaLN at initialisation. zero (the reference): every modulation is zero, so each block is the
    identity and Q(s, a, g) starts constant. open: the gates' biases start at 1, so Q's blocks start as
    V's plain pre-norm blocks (s and g reach Q from the first update); the action still enters through
    zero-initialised weights. A diagnosis switch (docs/results.md), not the paper's setting."""
    critic_action: Literal["adaln", "token", "head"] = "adaln"
    """How the action enters Q. adaln (the reference): AdaLN modulation of every block (``critic_init``).
    token: the embedded action is one more token beside the state's entities, and Q's blocks are V's
    plain ones, so s, g and a all reach Q from the first update (docs/results.md, "A critic that learns
    at V's pace"). head: Q's encoder is V's, an EIT of (s, g) alone, and the embedded action joins its
    (s, g) summary at the head's input, so Q's dependence on the action is an MLP's (docs/results.md,
    "Can an entity-centric critic learn which action is better"). token and head are not the paper's."""
    critic_head_norm: bool = True
    """Q's head: [Linear -> GELU -> LayerNorm] x 3 -> Linear (true, the reference's, as in its MLP
    critics) or V's head without the LayerNorms (false). A diagnosis switch, not the paper's setting: the
    normed head keeps an EIT critic fitted alone slower than V over its first few hundred updates, yet
    inside IQL the critic without it did worse (docs/results.md)."""

    actor: Literal["eit", "mlp"] = "eit"
    """The policy network. eit (the paper's): an EIT over the entity tokens. mlp: GCIQL's actor (an MLP
    of iql.hidden_dim x iql.num_layers) on the flattened entity arrays, so the agent is EC-IQL's V and Q
    with a flat policy, and is tied to its training entity count. A diagnosis switch (docs/results.md,
    "Which network holds the policy back"), not the paper's setting."""
    value_networks: Literal["eit", "mlp", "mlp_v", "mlp_q"] = "eit"
    """V and Q. eit (the paper's): EITs over the entity tokens. mlp: GCIQL's V and twin Q (MLPs of
    iql.hidden_dim x iql.num_layers with LayerNorm) on the flattened entity arrays, so the agent is
    GCIQL's value networks under EC-IQL's policy, tied to its training entity count. mlp_v: GCIQL's V
    with the EIT Q; mlp_q: the EIT V with GCIQL's twin Q (which of the two holds EC-IQL back). Diagnosis
    switches (docs/results.md, "Which network holds EC-IQL back"), not the paper's setting; the critic_*
    switches shape the EIT Q and need their defaults when Q is an MLP."""

    @property
    def flat_value(self) -> bool:
        """V is GCIQL's MLP (``value_networks`` mlp or mlp_v)."""
        return self.value_networks in ("mlp", "mlp_v")

    @property
    def flat_critic(self) -> bool:
        """Q is GCIQL's twin MLP (``value_networks`` mlp or mlp_q)."""
        return self.value_networks in ("mlp", "mlp_q")

    def __post_init__(self) -> None:
        defaults = {"critic_init": "zero", "critic_action": "adaln", "critic_head_norm": True}
        changed = [name for name, default in defaults.items() if getattr(self, name) != default]
        if self.flat_critic and changed:
            raise ValueError(
                f"eit.value_networks={self.value_networks!r} has no EIT critic for "
                f"{', '.join('eit.' + n for n in changed)} to shape; leave them at their defaults or use "
                "value_networks='eit' or 'mlp_v'"
            )
        if self.critic_action != "adaln" and self.critic_init != "zero":
            raise ValueError(
                f"eit.critic_init={self.critic_init!r} sets the AdaLN gates, which "
                f"eit.critic_action={self.critic_action!r} does not have; leave critic_init at 'zero' or use "
                "critic_action='adaln'"
            )


def _init_block_linears(module: nn.Module) -> None:
    for m in module.modules():
        if isinstance(m, nn.Linear):
            nn.init.normal_(m.weight, std=0.02)
            if m.bias is not None:
                nn.init.zeros_(m.bias)


class EntityAttention(nn.Module):
    """Multi-head attention without biases; queries from x, keys and values from ``context``.

    Eager: with few tokens (queries x keys <= ``SMALL_ATTENTION``, e.g. 4 entities) the scores of all
    heads are one elementwise product and a matmul with a fixed 0/1 head-sum matrix, faster on CPU than
    the fused kernel, whose per-(sample, head) overhead dominates at head width 8. Larger sets use the
    fused kernel in float32 (its bfloat16 CPU path is slower at these sizes).
    Compiled training (torch.compile with gradients): sets up to ``SMALL_ATTENTION_COMPILED`` pairs (the
    Subgoal Diffuser's 12 tokens too) are products summed within each head, which inductor fuses with
    their backward into a few reductions (about 10% faster than the fused kernel for the diffuser's
    update; slower than it without gradients, so compiled sampling keeps the eager rules).
    benchmarks/bench_attention.py measures the eager choices."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        if dim % heads:
            raise ValueError(f"embed_dim={dim} is not divisible by heads={heads}")
        self.heads = heads
        self.q = nn.Linear(dim, dim, bias=False)
        self.kv = nn.Linear(dim, 2 * dim, bias=False)
        self.out = nn.Linear(dim, dim, bias=False)
        head_sum = torch.zeros(dim, heads)
        head_sum[torch.arange(dim), torch.arange(dim) // (dim // heads)] = 1.0
        self.register_buffer("head_sum", head_sum, persistent=False)

    def forward(self, x: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape
        m, h = context.shape[1], self.heads
        q = self.q(x)
        k, v = self.kv(context).chunk(2, dim=-1)
        if torch.compiler.is_compiling() and torch.is_grad_enabled() and n * m <= SMALL_ATTENTION_COMPILED:
            c = d // h
            scores = (q.view(b, n, 1, h, c) * k.view(b, 1, m, h, c)).sum(-1) * c**-0.5  # (B, N, M, heads)
            weights = torch.softmax(scores.float(), dim=2).to(v.dtype)
            return self.out((weights[..., None] * v.view(b, 1, m, h, c)).sum(2).view(b, n, d))
        if n * m <= SMALL_ATTENTION:
            g = self.head_sum.to(q.dtype)
            scores = ((q[:, :, None] * k[:, None]) @ g) * (d // h) ** -0.5  # (B, N, M, heads)
            weights = torch.softmax(scores.float(), dim=2).to(v.dtype)
            return self.out(((weights @ g.t()) * v[:, None]).sum(2))
        # Self-attention over a dozen tokens: pack PACK samples into one sequence with a block-diagonal
        # mask, so the fused kernel runs a quarter as many (sequence, head) problems.
        pack = next(g for g in (PACK, 2, 1) if b % g == 0) if n == m and n * PACK <= 64 else 1
        with torch.autocast(x.device.type, enabled=False):
            q, k, v = (z.float().reshape(b // pack, -1, h, d // h).transpose(1, 2) for z in (q, k, v))
            block = _make_block_diagonal if torch.compiler.is_compiling() else _block_diagonal
            mask = block(n, pack, x.device) if pack > 1 else None
            y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask).transpose(1, 2).reshape(b, n, d)
        return self.out(y)


def _make_block_diagonal(tokens: int, blocks: int, device: torch.device) -> torch.Tensor:
    return torch.block_diag(*[torch.ones(tokens, tokens, dtype=torch.bool, device=device)] * blocks)


_block_diagonal = functools.cache(_make_block_diagonal)  # eager: made once per size (a traced graph: inline)


class EITBlock(nn.Module):
    """Pre-norm transformer block over entity tokens: self- or cross-attention, then a 2-hidden-layer
    MLP; with ``adaln`` each residual branch is modulated by (shift, scale, gate) from a vector e."""

    def __init__(
        self,
        dim: int,
        heads: int,
        hidden: int,
        cross: bool = False,
        adaln: bool = False,
        open_gates: bool = False,
    ):
        super().__init__()
        self.cross, self.adaln = cross, adaln
        self.norm1 = nn.LayerNorm(dim, eps=1e-6, elementwise_affine=not adaln)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6, elementwise_affine=not adaln)
        self.norm_context = nn.LayerNorm(dim, eps=1e-6) if cross else None
        self.attn = EntityAttention(dim, heads)
        self.mlp = nn.Sequential(
            nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, hidden), nn.GELU(), nn.Linear(hidden, dim)
        )
        self.modulation = nn.Linear(dim, 6 * dim) if adaln else None
        _init_block_linears(self)
        if adaln:  # starts as the identity map (open_gates: as a plain block)
            nn.init.zeros_(self.modulation.weight)
            nn.init.zeros_(self.modulation.bias)
            if open_gates:
                with torch.no_grad():
                    self.modulation.bias[2 * dim : 3 * dim] = 1.0  # gate1
                    self.modulation.bias[5 * dim :] = 1.0  # gate2

    def forward(
        self, x: torch.Tensor, context: torch.Tensor | None = None, cond: torch.Tensor | None = None
    ) -> torch.Tensor:
        if self.adaln:
            shift1, scale1, gate1, shift2, scale2, gate2 = self.modulation(cond)[:, None].chunk(6, dim=-1)
            h = self.norm1(x) * (1 + scale1) + shift1
            x = x + gate1 * self.attn(h, self.norm_context(context) if self.cross else h)
            return x + gate2 * self.mlp(self.norm2(x) * (1 + scale2) + shift2)
        h = self.norm1(x)
        x = x + self.attn(h, self.norm_context(context) if self.cross else h)
        return x + self.mlp(self.norm2(x))


def _projection(in_dim: int, hidden: int, out_dim: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(in_dim, hidden), nn.LayerNorm(hidden), nn.GELU(), nn.Linear(hidden, out_dim)
    )


class EntityProjection(nn.Module):
    """Entity features F -> tokens d, shared by state and goal entities; adds the view vectors."""

    def __init__(self, feature_dim: int, config: EITConfig):
        super().__init__()
        d, hidden = config.embed_dim, config.hidden_dim
        self.feature_dim = feature_dim
        self.split = config.particle_split
        if self.split:
            if feature_dim <= EXPLICIT_PARTICLE_FEATURES:
                raise ValueError(
                    f"particle_split needs more than {EXPLICIT_PARTICLE_FEATURES} features, got {feature_dim}"
                )
            self.explicit = _projection(EXPLICIT_PARTICLE_FEATURES, hidden, d // 2)
            self.visual = _projection(feature_dim - EXPLICIT_PARTICLE_FEATURES, hidden, d - d // 2)
        else:
            self.proj = _projection(feature_dim, hidden, d)
        self.views = config.views
        self.view_embedding = nn.Parameter(0.02 * torch.randn(config.views, d)) if config.views > 1 else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[-1] != self.feature_dim:
            raise ValueError(
                f"entities have {x.shape[-1]} features; this network was built for {self.feature_dim}"
            )
        if self.split:
            k = EXPLICIT_PARTICLE_FEATURES
            tokens = torch.cat([self.explicit(x[..., :k]), self.visual(x[..., k:])], dim=-1)
        else:
            tokens = self.proj(x)
        if self.view_embedding is not None:
            b, m, d = tokens.shape
            if m % self.views:
                raise ValueError(f"{m} entity tokens do not split into {self.views} equal views")
            tokens = (tokens.view(b, self.views, m // self.views, d) + self.view_embedding[:, None]).view(
                b, m, d
            )
        return tokens


class EITEncoder(nn.Module):
    """proj -> Self -> Cross(goal) -> Self -> Agg -> LayerNorm: a (B, d) summary of (s, g).

    With ``adaln`` every block (and the final norm) is modulated by a conditioning vector (Q's action)."""

    def __init__(self, feature_dim: int, config: EITConfig, adaln: bool = False):
        super().__init__()
        d, h, hidden = config.embed_dim, config.heads, config.hidden_dim
        self.adaln = adaln
        self.project = EntityProjection(feature_dim, config)
        open_gates = config.critic_init == "open"
        block = functools.partial(EITBlock, d, h, hidden, adaln=adaln, open_gates=open_gates)
        self.self1 = block()
        self.cross = block(cross=True)
        self.self2 = block()
        self.aggregate = block(cross=True)
        self.query = nn.Parameter(0.02 * torch.randn(1, 1, d))
        if adaln:
            self.final_norm = nn.LayerNorm(d, eps=1e-6, elementwise_affine=False)
            self.final_modulation = nn.Linear(d, 2 * d)
            nn.init.zeros_(self.final_modulation.weight)
            nn.init.zeros_(self.final_modulation.bias)
        else:
            self.final_norm = nn.LayerNorm(d)

    def forward(
        self,
        s: torch.Tensor,
        g: torch.Tensor,
        cond: torch.Tensor | None = None,
        extra_token: torch.Tensor | None = None,
    ) -> torch.Tensor:
        x, goal = self.project(s), self.project(g)
        if extra_token is not None:  # (B, d), e.g. Q's action: one more token beside the state's entities
            x = torch.cat([x, extra_token[:, None].to(x.dtype)], dim=1)
        x = self.self1(x, cond=cond)
        x = self.cross(x, goal, cond=cond)
        x = self.self2(x, cond=cond)
        z = self.aggregate(self.query.repeat(len(x), 1, 1), x, cond=cond)[:, 0]  # repeat: FlopCounter-safe
        if not self.adaln:
            return self.final_norm(z)
        shift, scale = self.final_modulation(cond).chunk(2, dim=-1)
        return self.final_norm(z) * (1 + scale) + shift


def _head(in_dim: int, hidden: int, out_dim: int, layer_norm: bool = False) -> nn.Sequential:
    layers: list[nn.Module] = []
    width = in_dim
    for _ in range(3):
        layers += [nn.Linear(width, hidden), nn.GELU()] + ([nn.LayerNorm(hidden)] if layer_norm else [])
        width = hidden
    layers.append(Float32Linear(width, out_dim))
    return nn.Sequential(*layers)


class EITValue(nn.Module):
    """V(s, g), shape (B,)."""

    def __init__(self, feature_dim: int, config: EITConfig):
        super().__init__()
        self.encoder = EITEncoder(feature_dim, config)
        self.head = _head(config.embed_dim, config.hidden_dim, 1)

    def forward(self, s: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        return self.head(self.encoder(s, g)).squeeze(-1)


class EITActor(nn.Module):
    """Deterministic policy a = tanh(head(EIT(s, g))), shape (B, A)."""

    def __init__(self, feature_dim: int, action_dim: int, config: EITConfig):
        super().__init__()
        self.encoder = EITEncoder(feature_dim, config)
        self.head = _head(config.embed_dim, config.hidden_dim, action_dim)

    def forward(self, s: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.head(self.encoder(s, g)))


class EITCritic(nn.Module):
    """Q(s, a, g), shape (B,): the action conditions every block by AdaLN (the reference), joins the
    state's entities as one more token (``critic_action='token'``), or joins the EIT's (s, g) summary at
    the head (``critic_action='head'``)."""

    def __init__(self, feature_dim: int, action_dim: int, config: EITConfig):
        super().__init__()
        d, hidden = config.embed_dim, config.hidden_dim
        self.action_input = config.critic_action
        self.action_embedding = nn.Sequential(nn.Linear(action_dim, hidden), nn.GELU(), nn.Linear(hidden, d))
        self.encoder = EITEncoder(feature_dim, config, adaln=self.action_input == "adaln")
        head_in = 2 * d if self.action_input == "head" else d
        self.head = _head(head_in, hidden, 1, layer_norm=config.critic_head_norm)

    def forward(self, s: torch.Tensor, a: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        action = self.action_embedding(a)
        if self.action_input == "token":
            return self.head(self.encoder(s, g, extra_token=action)).squeeze(-1)
        if self.action_input == "head":
            z = self.encoder(s, g)
            return self.head(torch.cat([z, action.to(z.dtype)], dim=-1)).squeeze(-1)
        return self.head(self.encoder(s, g, cond=action)).squeeze(-1)


class EITTwinQ(nn.Module):
    """Two independently initialised EIT critics; ``forward`` returns both, shape (2, B)."""

    def __init__(self, feature_dim: int, action_dim: int, config: EITConfig):
        super().__init__()
        self.critics = nn.ModuleList(EITCritic(feature_dim, action_dim, config) for _ in range(2))

    def forward(self, s: torch.Tensor, a: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        return torch.stack([critic(s, a, g) for critic in self.critics])

    def q1(self, s: torch.Tensor, a: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        return self.critics[0](s, a, g)


class EITSubgoalActor(nn.Module):
    """EC-SGIQL AWR's deterministic subgoal model: one output entity per input state entity, (B, M, F).

    proj -> Self -> Cross(goal) -> Self -> Self, then per token LayerNorm -> MLP head."""

    def __init__(self, feature_dim: int, config: EITConfig):
        super().__init__()
        d, h, hidden = config.embed_dim, config.heads, config.hidden_dim
        self.project = EntityProjection(feature_dim, config)
        self.self1 = EITBlock(d, h, hidden)
        self.cross = EITBlock(d, h, hidden, cross=True)
        self.self2 = EITBlock(d, h, hidden)
        self.self3 = EITBlock(d, h, hidden)
        self.norm = nn.LayerNorm(d)
        self.head = _head(d, hidden, feature_dim)

    def forward(self, s: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        x = self.self1(self.project(s))
        x = self.cross(x, self.project(g))
        x = self.self3(self.self2(x))
        return self.head(self.norm(x))
