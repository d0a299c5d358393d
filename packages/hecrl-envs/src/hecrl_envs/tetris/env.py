"""Push-Tetris: a pusher disc moves 1-7 Tetris blocks to goal poses in 2-D (pymunk physics).

World 512 x 512 px (y down), walls at the border, a kinematic pusher (radius 15) that tracks the target
``position + 100 * action`` with a PD law (k_p 100, k_v 20) over 10 substeps of 0.01 s, and blocks that
move only while pushed (space damping 0: all velocity is removed every substep, i.e. quasi-static).

Observation (a Dict, GoalEnv style):

- ``observation``: ``obs_type="state"``: float32 (1 + n, 11): the agent row [x, y, 0] then one row per
  block [x, y, theta] (pixels, radians), each followed by a one-hot of length 8 (slot 0 the agent, slot
  1 + type index a block; the type is the block's identity). ``obs_type="pixels"``: uint8
  (1, S, S, 3), the top view with exact flat colours (no anti-aliasing, no contact markers).
- ``goal``: the goal in the same modality.
- ``achieved_goal`` / ``desired_goal``: float64 (4n,): per block (x, y, theta, type index) now / at the
  goal. The type travels with the pose so that ``compute_reward`` needs no env state: a dataset's
  reward relabelling calls it on a fresh env whose own block types are unrelated.
  ``compute_reward`` on them is the coverage success test, computed from the poses (no rendered image
  needed): coverage_j = area(block j now AND block j at the goal) / area(block j at the goal), by a
  400-point quadrature (a 3 px grid in the block's frame); success when every coverage >= 0.85. (The
  reference counts pixels of 128 x 128 colour masks of rendered images.) The Chamfer distance uses
  128 x 128 masks rasterised from the poses (no occlusion by the pusher, no outlines).
"""

from __future__ import annotations

import cv2
import gymnasium as gym
import numpy as np
import pymunk
from gymnasium import spaces

from hecrl_envs.goal_env import GoalEnv
from hecrl_envs.tetris.collector import ConstrainedRandomPolicy
from hecrl_envs.tetris.shapes import NAMES, SHAPES, Shape
from hecrl_envs.tetris.world import (
    ACTION_SCALE,
    AGENT_RADIUS,
    DT,
    KP,
    KV,
    SUBSTEPS,
    WALL_CORNERS,
    WALL_RADIUS,
    WORLD,
)

SUCCESS_COVERAGE = 0.85
METRIC_SIZE = 128  # coverage and Chamfer grid (the reference's 128 px images)
CHAMFER_NORMALISER = 41.0  # the reference's: the mean Chamfer of random 3-object start/goal pairs
FEATURES = 11
ONE_HOT = 8
MOVED_PX = 3.0  # an interaction: some block moved at least this far (L1, px) in one step
GRID = 128.0 * np.array([(i, j) for i in (1, 2, 3) for j in (1, 2, 3)], dtype=np.float64)
REWARD_TYPES = ("sparse", "step", "dense")
BACKGROUND, AGENT_COLOR, WALL_COLOR = (255, 255, 255), (0, 0, 0), (211, 211, 211)


def rasterise(shape: Shape, pose: np.ndarray, size: int = METRIC_SIZE) -> np.ndarray:
    """Boolean (size, size) mask of ``shape`` at ``pose``: the pixels whose centres lie inside a part.

    Pixel-centre sampling keeps the mask's area equal to the polygon's (unlike edge-inclusive fills);
    rendered images colour exactly these pixels, so masks taken by colour equal these."""
    mask = np.zeros((size, size), dtype=bool)
    scale = size / WORLD
    reach = _REACH[shape.name] * scale + 1.0
    cx, cy = pose[0] * scale, pose[1] * scale
    x0, x1 = max(int(cx - reach), 0), min(int(cx + reach) + 2, size)
    y0, y1 = max(int(cy - reach), 0), min(int(cy + reach) + 2, size)
    if x1 <= x0 or y1 <= y0:
        return mask
    dx = (np.arange(x0, x1) + 0.5) / scale - pose[0]  # pixel centres relative to the block, world px
    dy = (np.arange(y0, y1) + 0.5) / scale - pose[1]
    c, s = np.cos(pose[2]), np.sin(pose[2])
    u = c * dx[None, :] + s * dy[:, None]  # in the block's local frame
    v = -s * dx[None, :] + c * dy[:, None]
    inside = np.zeros(u.shape, dtype=bool)
    for bx0, bx1, by0, by1 in _BOXES[shape.name]:
        inside |= (u >= bx0) & (u <= bx1) & (v >= by0) & (v <= by1)
    mask[y0:y1, x0:x1] = inside
    return mask


def coverage(achieved: np.ndarray, desired: np.ndarray) -> np.ndarray:
    """Per-block coverage (..., n): the fraction of block j's goal area that block j now covers, for
    goal vectors ``achieved`` and ``desired`` of shape (..., 4n) (x, y, theta, type per block; the
    types are read from ``desired``). Computed from the poses alone: a fixed grid of points inside each
    block at its goal pose (a 3 px grid, 400 points per block) is mapped into the block's current frame
    and tested against its rectangles, vectorised over the batch."""
    a = np.asarray(achieved, dtype=np.float64)
    d = np.asarray(desired, dtype=np.float64)
    if a.shape[-1] % 4 or d.shape[-1] != a.shape[-1]:
        raise ValueError(f"goal vectors {a.shape} and {d.shape} must both be (..., 4n): x, y, theta, type")
    batch = np.broadcast_shapes(a.shape, d.shape)[:-1]
    n = a.shape[-1] // 4
    a = np.broadcast_to(a, (*batch, 4 * n)).reshape(-1, 4)  # one row per (sample, block)
    d = np.broadcast_to(d, (*batch, 4 * n)).reshape(-1, 4)
    out = np.zeros(len(a))
    types = np.rint(d[:, 3]).astype(int)
    for name in NAMES:
        rows = np.flatnonzero(types == SHAPES[name].index)
        if not len(rows):
            continue
        ar, dr = a[rows], d[rows]
        px, py = _POINTS[name].T
        c, s = np.cos(dr[:, 2:3]), np.sin(dr[:, 2:3])
        wx = c * px - s * py + dr[:, 0:1] - ar[:, 0:1]  # goal points, relative to the block now
        wy = s * px + c * py + dr[:, 1:2] - ar[:, 1:2]
        c, s = np.cos(ar[:, 2:3]), np.sin(ar[:, 2:3])
        u, v = c * wx + s * wy, -s * wx + c * wy  # in the block's current local frame
        inside = np.zeros(u.shape, dtype=bool)
        for x0, x1, y0, y1 in _BOXES[name]:
            inside |= (u >= x0) & (u <= x1) & (v >= y0) & (v <= y1)
        out[rows] = inside.mean(axis=1)
    return out.reshape(*batch, n)


_POINTS = {name: shape.sample_points() for name, shape in SHAPES.items()}
_BOXES = {name: shape.boxes() for name, shape in SHAPES.items()}
_REACH = {
    name: max(float(np.linalg.norm(p, axis=1).max()) for p in shape.polygons)
    for name, shape in SHAPES.items()
}


def distance_to(mask: np.ndarray) -> np.ndarray:
    """Euclidean distance (pixels) from every pixel to the nearest pixel of ``mask``."""
    return cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)


def chamfer(now: list[np.ndarray], goal_distances: list[np.ndarray], goal: list[np.ndarray]) -> float:
    """Mean over blocks of the symmetric mean nearest-pixel distance between the masks now and at the
    goal, / 41 (the reference's normaliser); an empty mask counts as the image diagonal. ``goal_distances``
    are ``distance_to`` of the goal masks (fixed per episode)."""
    total = []
    for a, goal_distance, b in zip(now, goal_distances, goal, strict=True):
        if not a.any() or not b.any():
            total.append(float(np.hypot(*a.shape)))
            continue
        # goal -> now: a distance transform of ``a`` over the bounding box of both masks is exact
        # (every pixel of ``a`` is inside it) and much cheaper than over the whole image
        rows, cols = np.nonzero(a | b)
        box = (slice(rows.min(), rows.max() + 1), slice(cols.min(), cols.max() + 1))
        total.append((goal_distance[a].mean() + distance_to(a[box])[b[box]].mean()) / 2)
    return float(np.mean(total) / CHAMFER_NORMALISER)


class PushTetrisEnv(GoalEnv):
    """Push 1-7 distinct Tetris blocks to their goal poses; see the module docstring.

    A ``GoalEnv``: ``reset`` calls ``super().reset``, where GoalEnv checks the Dict observation space.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        num_objects: int = 3,
        object_types: tuple[str, ...] | list[str] | None = None,
        obs_type: str = "state",
        reward_type: str = "sparse",
        image_size: int = 128,
        reference_cog: bool = False,
        friction: float = 0.0,
        goal_observation: bool = True,
        render_mode: str | None = None,
    ):
        if not isinstance(num_objects, (int, np.integer)) or not 1 <= num_objects <= len(NAMES):
            raise ValueError(f"num_objects={num_objects!r} must be an integer in 1..{len(NAMES)}")
        if object_types is not None:
            unknown = [t for t in object_types if t not in SHAPES]
            if unknown:
                raise ValueError(f"unknown block types {unknown}; the types are {list(NAMES)}")
            if len(set(object_types)) != len(object_types) or len(object_types) < num_objects:
                raise ValueError(
                    f"object_types={list(object_types)} must be at least num_objects={num_objects} "
                    "distinct types"
                )
        if obs_type not in ("state", "pixels"):
            raise ValueError(f"obs_type={obs_type!r} is not one of ('state', 'pixels')")
        if reward_type not in REWARD_TYPES:
            raise ValueError(f"reward_type={reward_type!r} is not one of {REWARD_TYPES}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode={render_mode!r}: only 'rgb_array' (or None) is supported")
        self.num_objects = int(num_objects)
        self.object_types = tuple(object_types) if object_types is not None else NAMES
        self.obs_type, self.reward_type = obs_type, reward_type
        if friction < 0:
            raise ValueError(f"friction={friction} must be >= 0")
        self.image_size, self.reference_cog, self.friction = image_size, reference_cog, float(friction)
        self.goal_observation, self.render_mode = goal_observation, render_mode
        n = self.num_objects
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        if obs_type == "state":
            obs_space = spaces.Box(-np.inf, np.inf, shape=(1 + n, FEATURES), dtype=np.float32)
        else:
            obs_space = spaces.Box(0, 255, shape=(1, image_size, image_size, 3), dtype=np.uint8)
        pose_space = spaces.Box(-np.inf, np.inf, shape=(4 * n,), dtype=np.float64)
        entries = {"observation": obs_space, "achieved_goal": pose_space, "desired_goal": pose_space}
        if goal_observation:
            entries["goal"] = obs_space
        self.observation_space = spaces.Dict(entries)
        self.shapes: list[Shape] = [SHAPES[t] for t in self.object_types[:n]]
        self.goal_poses = np.zeros((n, 3))
        self.goal_agent = np.zeros(2)
        self._goal_masks: list[np.ndarray] = []
        self._goal_distances: list[np.ndarray] = []
        self._goal_obs = None
        self._build_space()

    # ----- physics -----
    def _build_space(self) -> None:
        space = pymunk.Space()
        space.gravity = (0.0, 0.0)
        space.damping = 0.0  # every substep removes all velocity: blocks move only while pushed
        corners = zip(WALL_CORNERS, WALL_CORNERS[1:] + WALL_CORNERS[:1], strict=True)
        shapes = [pymunk.Segment(space.static_body, a, b, WALL_RADIUS) for a, b in corners]
        self.agent = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        shapes.append(pymunk.Circle(self.agent, AGENT_RADIUS))
        for shape in shapes:
            shape.friction = self.friction  # pymunk multiplies the two shapes' frictions
        space.add(self.agent, *shapes)
        self.blocks = []
        for shape in self.shapes:
            # the reference's moment: moment_for_poly(mass 1) per part about the local origin, summed
            moment = sum(pymunk.moment_for_poly(1.0, p.tolist()) for p in shape.polygons)
            body = pymunk.Body(1.0, moment)
            cog = shape.reference_cog() if self.reference_cog else shape.centroid()
            body.center_of_gravity = tuple(cog)
            parts = [pymunk.Poly(body, p.tolist()) for p in shape.polygons]
            for part in parts:
                part.friction = self.friction  # 0: the reference sets friction on bodies, a no-op in pymunk
            space.add(body, *parts)
            self.blocks.append(body)
        self.space = space

    def _set_state(self, agent_xy: np.ndarray, poses: np.ndarray) -> None:
        self.agent.position = tuple(agent_xy)
        self.agent.velocity = (0.0, 0.0)
        for body, pose in zip(self.blocks, poses, strict=True):
            body.angle = float(pose[2])  # angle first: position is the local origin's world location
            body.position = (float(pose[0]), float(pose[1]))
            body.velocity, body.angular_velocity = (0.0, 0.0), 0.0
        self.space.reindex_shapes_for_body(self.agent)
        for body in self.blocks:
            self.space.reindex_shapes_for_body(body)
        self.space.step(DT)  # let the state take effect (separates rare overlaps)

    @property
    def block_poses(self) -> np.ndarray:
        return np.array([[b.position.x, b.position.y, b.angle] for b in self.blocks])

    @property
    def agent_position(self) -> np.ndarray:
        return np.array(self.agent.position)

    # ----- observations -----
    def _state(self) -> np.ndarray:
        state = np.zeros((1 + self.num_objects, FEATURES), dtype=np.float32)
        state[0, :2] = self.agent_position
        state[0, 3] = 1.0
        state[1:, :3] = self.block_poses
        for j, shape in enumerate(self.shapes):
            state[1 + j, 3 + 1 + shape.index] = 1.0
        return state

    def render_image(self, size: int | None = None, agent_xy=None, poses=None) -> np.ndarray:
        """The top view (size, size, 3) uint8 of the current state (or of ``agent_xy`` / ``poses``)."""
        size = self.image_size if size is None else size
        canvas = np.full((size, size, 3), BACKGROUND, dtype=np.uint8)
        scale = size / WORLD
        corners = np.round(np.array(WALL_CORNERS) * scale).astype(np.int32)
        cv2.polylines(canvas, [corners], True, WALL_COLOR, max(1, round(2 * WALL_RADIUS * scale)))
        poses = self.block_poses if poses is None else poses
        for shape, pose in zip(self.shapes, poses, strict=True):
            canvas[rasterise(shape, pose, size)] = shape.color
        agent = self.agent_position if agent_xy is None else agent_xy
        centres = (np.arange(size) + 0.5) / scale  # pixel centres in world px, as ``rasterise``
        disc = (centres[None, :] - agent[0]) ** 2 + (centres[:, None] - agent[1]) ** 2 <= AGENT_RADIUS**2
        canvas[disc] = AGENT_COLOR
        return canvas

    def _observe(self) -> np.ndarray:
        return self._state() if self.obs_type == "state" else self.render_image()[None]

    def _obs(self) -> dict:
        obs = {
            "observation": self._observe(),
            "achieved_goal": self._goal_vector(self.block_poses),
            "desired_goal": self._goal_vector(self.goal_poses),
        }
        if self.goal_observation:
            obs["goal"] = self._goal_obs.copy()  # a fresh array every call (callers may keep them)
        return obs

    # ----- task -----
    def _goal_vector(self, poses: np.ndarray) -> np.ndarray:
        types = np.array([s.index for s in self.shapes], dtype=np.float64)
        return np.column_stack([poses, types]).ravel()

    def compute_reward(self, achieved_goal, desired_goal, info=None) -> np.ndarray:
        """The reward of ``reward_type`` from goal vectors (poses and types); vectorised over leading axes."""
        cov = coverage(achieved_goal, desired_goal)
        return self._reward(cov)

    def _reward(self, cov: np.ndarray):
        passed = cov >= SUCCESS_COVERAGE
        if self.reward_type == "sparse":
            return np.where(passed.all(axis=-1), 0.0, -1.0)
        if self.reward_type == "step":
            return -(1.0 - passed.mean(axis=-1))
        return cov.mean(axis=-1) - 1.0

    def compute_terminated(self, achieved_goal, desired_goal, info=None):
        """Vectorised: all False, as in step (episodes run to their time limit)."""
        return np.zeros(np.shape(achieved_goal)[:-1], dtype=bool)

    def compute_truncated(self, achieved_goal, desired_goal, info=None):
        """Vectorised: all False, as in step (the TimeLimit wrapper truncates)."""
        return np.zeros(np.shape(achieved_goal)[:-1], dtype=bool)

    def _info(self, moved: bool) -> dict:
        poses = self.block_poses
        masks = [rasterise(s, p) for s, p in zip(self.shapes, poses, strict=True)]
        cov = coverage(self._goal_vector(poses), self._goal_vector(self.goal_poses))
        passed = cov >= SUCCESS_COVERAGE
        return {
            "coverage": cov,
            "final_coverage": float(cov.mean()),
            "is_success": bool(passed.all()),
            "success_fraction": float(passed.mean()),
            "chamfer": chamfer(masks, self._goal_distances, self._goal_masks),
            "was_agent_object_interaction": moved,
            "object_types": [s.name for s in self.shapes],
        }

    # ----- gym API -----
    def _sample(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        points = GRID[rng.permutation(len(GRID))[: 1 + self.num_objects]]
        angles = rng.uniform(0.0, 2 * np.pi, self.num_objects)
        return points[0], np.column_stack([points[1:], angles])

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if options:
            raise ValueError(f"unknown reset options {sorted(options)}; Push-Tetris takes none")
        rng = self.np_random
        order = rng.permutation(len(self.object_types))[: self.num_objects]
        self.shapes = [SHAPES[self.object_types[k]] for k in order]
        self._build_space()
        self.goal_agent, self.goal_poses = self._sample(rng)
        self._set_state(self.goal_agent, self.goal_poses)
        self.goal_poses = self.block_poses  # after the settling step
        self._goal_masks = [rasterise(s, p) for s, p in zip(self.shapes, self.goal_poses, strict=True)]
        self._goal_distances = [distance_to(m) for m in self._goal_masks]
        self._goal_obs = self._observe()
        goal_frame = self.render_image() if self.render_mode == "rgb_array" else None
        self._set_state(*self._sample(rng))
        info = self._info(moved=False)
        if goal_frame is not None:
            info["goal_frame"] = goal_frame
        return self._obs(), info

    def check_action(self, action) -> np.ndarray:
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (2,):
            raise ValueError(
                f"action has shape {a.shape}; expected (2,): a relative pusher target in [-1, 1]^2"
            )
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action {a} contains NaN or inf")
        if np.any(np.abs(a) > 1.0 + 1e-6):
            raise ValueError(f"action {a} is outside [-1, 1]; clip it before stepping")
        return a

    def step(self, action):
        a = np.zeros(2) if action is None else self.check_action(action)  # None: the pusher holds still
        before = self.block_poses
        target = np.clip(self.agent_position + ACTION_SCALE * a, 0.0, WORLD)
        for _ in range(SUBSTEPS):
            p, v = self.agent_position, np.array(self.agent.velocity)
            v = v + (KP * (target - p) - KV * v) * DT
            self.agent.velocity = tuple(v)
            self.space.step(DT)
        moved = bool(np.any(np.abs(self.block_poses[:, :2] - before[:, :2]).sum(axis=1) >= MOVED_PX))
        info = self._info(moved)
        reward = float(self._reward(info["coverage"]))
        return self._obs(), reward, False, False, info

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called with render_mode=None; pass render_mode='rgb_array' to gym.make")
            return None
        return self.render_image()

    def scripted_policy(self, rng: np.random.Generator | int | None = None, **settings):
        """The reference's "constrained random" data-collection policy for this env."""
        return ConstrainedRandomPolicy(self, rng, **settings)
