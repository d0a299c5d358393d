"""Online encoding at evaluation: a pixel env seen through a frozen encoder, as the latent dataset saw it.

``BatchEncoder`` does it for a vector of envs in the policy process (what ``hecrl_agents.evaluate``
uses): each step's camera images of every live env in one encoder call, each env's goal images once per
episode (in the same call as that step's observations). ``EncodedObservation(env, encoder)`` is the
single-env form, a Gymnasium wrapper: it replaces the ``observation`` and ``goal`` entries of the env's Dict
observation by their latents; every other entry (achieved / desired goal) is passed through. The goal
images are encoded once per reset, in the same batch as the first observation (views and goal views
together); each step then encodes only the new frame's views, in one batch.

``decode_subgoal`` draws a latent subgoal for videos: DLP particles are rendered by the DLP's decoder
with the background latent of the goal image (its mean, not a sample: quirk Q13), VQ-VAE latents are
decoded without re-quantisation; the result is shown beside the live camera image.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch

from hecrl_agents.encoders.base import (
    EncoderError,
    FrozenEncoder,
    autocast,
    images_to_tensor,
    tensor_to_images,
)
from hecrl_data.eval_envs import side_by_side

ENCODED_KEYS = ("observation", "goal")


class EncodedObservation(gym.ObservationWrapper):
    """``env``'s pixel ``observation`` / ``goal`` entries as latents of ``encoder`` (a FrozenEncoder)."""

    def __init__(self, env: gym.Env, encoder: FrozenEncoder):
        super().__init__(env)
        space = env.observation_space
        pixels = check_pixel_space(space, encoder)
        self.encoder = encoder
        self.views = int(pixels.shape[0])
        probe = encoder.encode_observation(np.zeros(pixels.shape, dtype=np.uint8))
        latent = gym.spaces.Box(-np.inf, np.inf, shape=probe.shape, dtype=np.float32)
        self.observation_space = gym.spaces.Dict(
            {k: (latent if k in ENCODED_KEYS else v) for k, v in space.spaces.items()}
        )
        self._goal_latent: np.ndarray | None = None
        self._goal_images: np.ndarray | None = None
        self._background: dict = {}

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._goal_images = obs.get("goal")
        self._background = {}
        if self._goal_images is None:
            self._goal_latent = None
            return self.observation(obs), info
        both = self.encoder.encode_observation(np.stack([obs["observation"], self._goal_images]))
        self._goal_latent = both[1]
        return self._encoded(obs, both[0]), info

    def observation(self, observation: dict) -> dict:
        return self._encoded(observation, self.encoder.encode_observation(observation["observation"]))

    def _encoded(self, observation: dict, latent: np.ndarray) -> dict:
        out = dict(observation)
        out["observation"] = latent
        if "goal" in out:
            if self._goal_latent is None:
                raise EncoderError("EncodedObservation: step() before reset()")
            out["goal"] = self._goal_latent.copy()
        return out

    # ----- subgoal pictures -----
    def decode_subgoal(self, subgoal: np.ndarray, views: list[int] | None = None) -> np.ndarray:
        """A latent subgoal (un-normalised, shaped like the encoded observation) as images (V', H, W, 3)."""
        views = list(range(self.views)) if views is None else list(views)
        return decode_subgoal(self.encoder, subgoal, self._goal_images, self.views, views, self._background)

    def render_subgoal(self, subgoal: np.ndarray, views: list[int] | None = None) -> np.ndarray:
        """The camera image of each view in ``views`` with the decoded ``subgoal`` beside it."""
        views = [0] if views is None else list(views)
        decoded = self.decode_subgoal(subgoal, views)
        live = self.env.unwrapped.render_views(views) if hasattr(self.env.unwrapped, "render_views") else None
        if live is None:
            live = np.stack([self.env.render()] * len(views))
        out = []
        for camera, image in zip(live, decoded, strict=True):
            out.append(side_by_side([camera, image]))
        return np.stack(out)


def check_pixel_space(space: gym.Space, encoder: FrozenEncoder) -> gym.spaces.Box:
    """The pixel ``observation`` space of an env's Dict observation, checked against the encoder."""
    if not isinstance(space, gym.spaces.Dict) or "observation" not in space.spaces:
        raise EncoderError(f"online encoding needs a Dict observation with 'observation'; got {space}")
    pixels = space["observation"]
    if pixels.dtype != np.uint8 or len(pixels.shape) != 4 or pixels.shape[-1] != 3:
        raise EncoderError(
            f"the env's observation is {pixels.shape} {pixels.dtype}; online encoding needs pixel "
            "views (V, H, W, 3) uint8: make the env with obs_type='pixels'"
        )
    if pixels.shape[1:3] != (encoder.image_size, encoder.image_size):
        raise EncoderError(
            f"the env renders {pixels.shape[1]}x{pixels.shape[2]} images; the encoder takes "
            f"{encoder.image_size}x{encoder.image_size} (pass image_size={encoder.image_size} to the env)"
        )
    return pixels


@torch.no_grad()
def decode_subgoal(
    encoder: FrozenEncoder,
    subgoal: np.ndarray,
    goal_images: np.ndarray | None,
    num_views: int,
    views: list[int],
    background: dict,
) -> np.ndarray:
    """A latent subgoal (un-normalised, shaped like an encoded observation of ``num_views`` views) as
    images (len(views), H, W, 3). DLP draws the particles over the background latent of ``goal_images``,
    computed once and kept in ``background`` (a dict the caller clears when the goal changes)."""
    model, device = encoder.model, encoder.device
    x = torch.as_tensor(np.asarray(subgoal, dtype=np.float32), device=device)
    with autocast(encoder.precision, device):
        if encoder.kind == "dlp":
            particles = x.reshape(num_views, -1, x.shape[-1])[views]
            if "latent" not in background:
                if goal_images is None:
                    raise EncoderError("decoding a DLP subgoal needs the goal images of a reset env")
                goal = images_to_tensor(goal_images, encoder.image_size, device)
                background["latent"] = model.background_latent(goal, sample=False).float()
            images = model.decode_particles(particles, background["latent"][views])
        else:
            images = model.decode_latent(x.reshape(num_views, -1)[views])
    return tensor_to_images(images.float())


class BatchEncoder:
    """Online encoding for a vector of ``num_envs`` pixel envs (see the module docstring)."""

    def __init__(self, encoder: FrozenEncoder, num_envs: int, observation_space: gym.Space):
        self.encoder = encoder
        self.views = int(check_pixel_space(observation_space, encoder).shape[0])
        self._goal_images: list[np.ndarray | None] = [None] * num_envs
        self._goal_latents: list[np.ndarray | None] = [None] * num_envs
        self._background: list[dict] = [{} for _ in range(num_envs)]

    def begin(self, rows, goal_images: np.ndarray) -> None:
        """New episodes in ``rows`` with goal images (len(rows), V, H, W, 3), encoded on the next call."""
        for row, images in zip(rows, goal_images, strict=True):
            self._goal_images[row] = np.array(images)
            self._goal_latents[row] = None
            self._background[row] = {}

    def encode(self, images: np.ndarray, rows) -> tuple[np.ndarray, np.ndarray]:
        """Latent observations and goals of ``rows`` from their camera images (len(rows), V, H, W, 3), with
        the goals of newly begun rows in the same encoder call."""
        new = [row for row in rows if self._goal_latents[row] is None]
        batch = np.concatenate([images, np.stack([self._goal_images[row] for row in new])]) if new else images
        latents = self.encoder.encode_observation(batch)
        for row, latent in zip(new, latents[len(rows) :], strict=True):
            self._goal_latents[row] = latent
        return latents[: len(rows)], np.stack([self._goal_latents[row] for row in rows])

    def picture(self, subgoal: np.ndarray, row: int) -> np.ndarray:
        """The decoded ``subgoal`` of env ``row`` (view 0), (H, W, 3) uint8, for its video."""
        return decode_subgoal(
            self.encoder, subgoal, self._goal_images[row], self.views, [0], self._background[row]
        )[0]


def frozen_encoder(
    encoder_entry: dict, *, checkpoint: str | None = None, device: str = "cpu"
) -> FrozenEncoder:
    """The frozen encoder a latent dataset's metadata names (``metadata["encoder"]``).

    ``checkpoint`` overrides the recorded path (a moved file); its SHA-256 must match the recorded one."""
    from pathlib import Path

    from hecrl_agents.encoders.base import file_sha256, load_encoder

    path = Path(checkpoint or encoder_entry["checkpoint"])
    if not path.is_file():
        where = "given" if checkpoint else "recorded in the latent dataset"
        raise FileNotFoundError(
            f"the encoder checkpoint {path} ({where}) does not exist; pass its location with --encoder PATH"
        )
    digest = file_sha256(path)
    if encoder_entry.get("sha256") and digest != encoder_entry["sha256"]:
        raise EncoderError(
            f"{path} has SHA-256 {digest[:12]}..., "
            f"but the latents were made by {encoder_entry['sha256'][:12]}...; "
            "pass the encoder checkpoint the latent dataset was encoded with (--encoder PATH)"
        )
    model, _ = load_encoder(path, expect_num_particles=encoder_entry.get("num_particles"))
    return FrozenEncoder(
        model,
        device,
        encoder_entry.get("precision", "fp32"),
        channels_last=encoder_entry.get("channels_last"),
    )


def encoded_env(
    env: gym.Env, encoder_entry: dict, *, checkpoint: str | None = None, device: str = "cpu"
) -> gym.Env:
    """``env`` wrapped with the encoder a latent dataset's metadata names (``metadata["encoder"]``)."""
    return EncodedObservation(env, frozen_encoder(encoder_entry, checkpoint=checkpoint, device=device))
