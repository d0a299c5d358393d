"""Offscreen multi-camera rendering for the MuJoCo environments.

Two render qualities:

- ``"fast"`` (default): no shadows, reflections or multisampling, and the arm drawn from a separate
  render model with decimated visual meshes (``meshes.py``). Before each frame the render model's
  kinematics are set from the physics state (``qpos``, mocap poses) and its geom and material colours
  copied, so the picture follows the simulation exactly while the physics model stays untouched.
- ``"full"``: MuJoCo's defaults (shadows, reflections, 4x multisampling) on the original meshes.

One ``mujoco.Renderer`` per environment, created on first use and reused.

``render(..., extra_geoms=...)`` draws decorative geoms (``SceneGeom``: e.g. translucent subgoal ghosts)
into the scene of every view after ``update_scene``: they appear in the picture only, never in either
model, so the physics is untouched.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import NamedTuple

import mujoco
import numpy as np

RENDER_QUALITIES = ("fast", "full")


class SceneGeom(NamedTuple):
    """A decorative geom drawn into the rendered scene only: world-frame pose, MuJoCo geom size."""

    type: int  # a mujoco.mjtGeom value, e.g. mujoco.mjtGeom.mjGEOM_BOX
    size: np.ndarray  # (3,) as in MjModel.geom_size (half-sizes for a box, radius first for a sphere)
    pos: np.ndarray  # (3,) centre, metres
    mat: np.ndarray  # (9,) row-major rotation matrix
    rgba: np.ndarray  # (4,) colour; alpha < 1 draws it translucent


def add_scene_geoms(scene: mujoco.MjvScene, geoms: Sequence[SceneGeom]) -> None:
    """Append ``geoms`` to ``scene`` (after ``update_scene``, before rendering)."""
    if scene.ngeom + len(geoms) > scene.maxgeom:
        raise RuntimeError(
            f"the scene holds {scene.ngeom} of at most {scene.maxgeom} geoms; {len(geoms)} more do not fit"
        )
    for geom in geoms:
        mujoco.mjv_initGeom(
            scene.geoms[scene.ngeom],
            int(geom.type),
            np.asarray(geom.size, dtype=np.float64),
            np.asarray(geom.pos, dtype=np.float64),
            np.asarray(geom.mat, dtype=np.float64).ravel(),
            np.asarray(geom.rgba, dtype=np.float32),
        )
        scene.ngeom += 1


class MultiViewRenderer:
    """Renders a list of cameras of one scene into a (views, H, W, 3) uint8 array."""

    def __init__(
        self,
        physics_model: mujoco.MjModel,
        render_model: mujoco.MjModel,
        cameras: list[str],
        height: int,
        width: int,
        quality: str,
    ):
        if quality not in RENDER_QUALITIES:
            raise ValueError(f"render quality {quality!r} is not one of {RENDER_QUALITIES}")
        self.physics_model = physics_model
        self.model = render_model
        self.separate = render_model is not physics_model
        self.data = mujoco.MjData(render_model) if self.separate else None
        self.camera_ids = [render_model.camera(name).id for name in cameras]
        self.height, self.width = height, width
        self.quality = quality
        self._renderer: mujoco.Renderer | None = None
        self._option = mujoco.MjvOption()

    def _make_renderer(self) -> mujoco.Renderer:
        model = self.model
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, self.height)
        if self.quality == "fast":
            model.vis.quality.offsamples = 0
        try:
            renderer = mujoco.Renderer(model, height=self.height, width=self.width)
        except Exception as error:
            raise RuntimeError(
                f"could not create MuJoCo's offscreen renderer (MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}): "
                f"{error}. On a machine without a display, set MUJOCO_GL=egl before Python first imports "
                "mujoco (importing hecrl_envs first does it for you) and install the EGL libraries "
                "(Debian/Ubuntu: apt-get install -y libegl1 libegl-mesa0 libgl1-mesa-dri)."
            ) from error
        if self.quality == "fast":
            renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
            renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        return renderer

    def _sync(self, physics_data: mujoco.MjData) -> mujoco.MjData:
        if not self.separate:
            return physics_data
        d = self.data
        d.qpos[:] = physics_data.qpos
        d.mocap_pos[:] = physics_data.mocap_pos
        d.mocap_quat[:] = physics_data.mocap_quat
        self.model.geom_rgba[:] = self.physics_model.geom_rgba
        self.model.mat_rgba[:] = self.physics_model.mat_rgba  # e.g. Scene's lock colours on the handles
        mujoco.mj_kinematics(self.model, d)
        mujoco.mj_camlight(self.model, d)
        return d

    def render(
        self,
        physics_data: mujoco.MjData,
        views: list[int] | None = None,
        extra_geoms: Sequence[SceneGeom] | None = None,
    ) -> np.ndarray:
        """Images (len(views), H, W, 3) uint8 of the cameras at positions ``views`` (default: all).

        ``extra_geoms``: decorative geoms added to every view's scene (drawn, not simulated).
        """
        if self._renderer is None:
            self._renderer = self._make_renderer()
        data = self._sync(physics_data)
        indices = range(len(self.camera_ids)) if views is None else views
        out = np.empty((len(indices), self.height, self.width, 3), dtype=np.uint8)
        for k, index in enumerate(indices):
            self._renderer.update_scene(data, camera=self.camera_ids[index], scene_option=self._option)
            if self.quality == "fast":  # update_scene resets the flags from the model defaults
                self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
                self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
            if extra_geoms:
                add_scene_geoms(self._renderer.scene, extra_geoms)
            self._renderer.render(out=out[k])
        return out

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def project_to_pixel(
    model: mujoco.MjModel, data: mujoco.MjData, camera: str, point: np.ndarray, height: int, width: int
) -> tuple[float, float]:
    """(row, col) at which a world point appears in a camera's image (pinhole model, fovy of the camera)."""
    cam = model.camera(camera).id
    rotation = data.cam_xmat[cam].reshape(3, 3)  # columns: camera x (right), y (up), z (backwards)
    local = rotation.T @ (np.asarray(point, dtype=float) - data.cam_xpos[cam])
    if local[2] >= 0:
        raise ValueError(f"point {point} is behind camera {camera!r}")
    focal = 0.5 * height / np.tan(np.radians(model.cam_fovy[cam]) / 2)
    col = width / 2 + focal * local[0] / -local[2]
    row = height / 2 - focal * local[1] / -local[2]
    return row, col
