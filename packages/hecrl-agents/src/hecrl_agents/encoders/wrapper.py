"""Online encoding at evaluation: a pixel env seen through a frozen encoder, as the latent dataset saw it.

``EncodedObservation(env, encoder)`` replaces the ``observation`` and ``goal`` entries of the env's Dict
observation by their latents; every other entry (achieved / desired goal) is passed through. The goal
images are encoded once per reset, in the same batch as the first observation (views and goal views
together); each step then encodes only the new frame's views, in one batch.

``render_subgoal(subgoal)`` draws a latent subgoal for videos: DLP particles are rendered by the
DLP's decoder with the background latent of the goal image (its mean, not a sample: quirk Q13), VQ-VAE
latents are decoded without re-quantisation; the result is shown beside the live camera image.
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

ENCODED_KEYS = ("observation", "goal")


class EncodedObservation(gym.ObservationWrapper):
    """``env``'s pixel ``observation`` / ``goal`` entries as latents of ``encoder`` (a FrozenEncoder)."""

    def __init__(self, env: gym.Env, encoder: FrozenEncoder):
        super().__init__(env)
        space = env.observation_space
        if not isinstance(space, gym.spaces.Dict) or "observation" not in space.spaces:
            raise EncoderError(f"EncodedObservation needs a Dict observation with 'observation'; got {space}")
        pixels = space["observation"]
        if pixels.dtype != np.uint8 or len(pixels.shape) != 4 or pixels.shape[-1] != 3:
            raise EncoderError(
                f"the env's observation is {pixels.shape} {pixels.dtype}; EncodedObservation needs pixel "
                "views (V, H, W, 3) uint8: make the env with obs_type='pixels'"
            )
        if pixels.shape[1:3] != (encoder.image_size, encoder.image_size):
            raise EncoderError(
                f"the env renders {pixels.shape[1]}x{pixels.shape[2]} images; the encoder takes "
                f"{encoder.image_size}x{encoder.image_size} (pass image_size={encoder.image_size} to the env)"
            )
        self.encoder = encoder
        self.views = int(pixels.shape[0])
        probe = encoder.encode_observation(np.zeros(pixels.shape, dtype=np.uint8))
        latent = gym.spaces.Box(-np.inf, np.inf, shape=probe.shape, dtype=np.float32)
        self.observation_space = gym.spaces.Dict(
            {k: (latent if k in ENCODED_KEYS else v) for k, v in space.spaces.items()}
        )
        self._goal_latent: np.ndarray | None = None
        self._goal_images: np.ndarray | None = None
        self._bg_latent: torch.Tensor | None = None

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._goal_images = obs.get("goal")
        self._bg_latent = None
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
    @torch.no_grad()
    def decode_subgoal(self, subgoal: np.ndarray, views: list[int] | None = None) -> np.ndarray:
        """A latent subgoal (un-normalised, shaped like the encoded observation) as images (V', H, W, 3)."""
        enc = self.encoder
        model, device = enc.model, enc.device
        views = list(range(self.views)) if views is None else list(views)
        x = torch.as_tensor(np.asarray(subgoal, dtype=np.float32), device=device)
        with autocast(enc.precision, device):
            if enc.kind == "dlp":
                particles = x.reshape(self.views, -1, x.shape[-1])[views]
                if self._bg_latent is None:
                    if self._goal_images is None:
                        raise EncoderError("decode_subgoal needs the goal images of a reset env")
                    goal = images_to_tensor(self._goal_images, enc.image_size, device)
                    self._bg_latent = model.background_latent(goal, sample=False).float()
                images = model.decode_particles(particles, self._bg_latent[views])
            else:
                images = model.decode_latent(x.reshape(self.views, -1)[views])
        return tensor_to_images(images.float())

    def render_subgoal(self, subgoal: np.ndarray, views: list[int] | None = None) -> np.ndarray:
        """The camera image of each view in ``views`` with the decoded ``subgoal`` beside it."""
        views = [0] if views is None else list(views)
        decoded = self.decode_subgoal(subgoal, views)
        live = self.env.unwrapped.render_views(views) if hasattr(self.env.unwrapped, "render_views") else None
        if live is None:
            live = np.stack([self.env.render()] * len(views))
        out = []
        for camera, image in zip(live, decoded, strict=True):
            if image.shape != camera.shape:
                image = _resize_nearest(image, camera.shape[:2])
            gap = np.full((camera.shape[0], 4, 3), 255, dtype=np.uint8)
            out.append(np.concatenate([camera, gap, image], axis=1))
        return np.stack(out)


def _resize_nearest(image: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    rows = (np.arange(shape[0]) * image.shape[0] / shape[0]).astype(int)
    cols = (np.arange(shape[1]) * image.shape[1] / shape[1]).astype(int)
    return image[rows][:, cols]


def encoded_env(
    env: gym.Env, encoder_entry: dict, *, checkpoint: str | None = None, device: str = "cpu"
) -> gym.Env:
    """``env`` wrapped with the encoder a latent dataset's metadata names (``metadata["encoder"]``).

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
    frozen = FrozenEncoder(
        model,
        device,
        encoder_entry.get("precision", "fp32"),
        channels_last=encoder_entry.get("channels_last"),
    )
    return EncodedObservation(env, frozen)
