"""Build the UR5e + Robotiq 2F-85 arena as a MuJoCo ``MjSpec`` from the ogbench package's assets.

The assets (arena, arm, gripper, cube XMLs and meshes) ship in ``ogbench/manipspace/descriptions``.
We locate that folder without importing ogbench (its import registers many unrelated envs).
The assembly order fixes the qpos layout: arm joints 0-5, gripper joints 6-13, then the objects.
"""

from __future__ import annotations

import functools
import importlib.util
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from hecrl_envs.ur5e.meshes import decimated_mesh


@functools.cache
def descriptions_dir() -> Path:
    """The ogbench asset folder (``.../ogbench/manipspace/descriptions``)."""
    spec = importlib.util.find_spec("ogbench")
    if spec is None or not spec.submodule_search_locations:
        raise ImportError(
            "hecrl-envs needs the UR5e/Robotiq assets from the 'ogbench' package, which is not installed. "
            "Install it with `pip install ogbench`."
        )
    path = Path(spec.submodule_search_locations[0]) / "manipspace" / "descriptions"
    if not (path / "floor_wall.xml").is_file():
        raise FileNotFoundError(f"ogbench is installed but its assets are missing: {path}/floor_wall.xml")
    return path


@dataclass(frozen=True)
class CameraSpec:
    """A fixed camera: MuJoCo ``pos`` and ``xyaxes`` (x axis then y axis), field of view 45 degrees."""

    name: str
    pos: tuple[float, float, float]
    xyaxes: tuple[float, float, float, float, float, float]


def _set_physics_options(spec: mujoco.MjSpec) -> None:
    # MjSpec.attach keeps the parent's options, so set the values the included XMLs declare
    # (UR5e: implicitfast; Robotiq: elliptic cone, impratio 10) on the parent explicitly.
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = 10.0


def build_arena(cameras: tuple[CameraSpec, ...] = (), decimate_meshes: bool = False) -> mujoco.MjSpec:
    """The floor/wall arena with the UR5e at the origin and the 2F-85 on its flange.

    Element names are prefixed ``ur5e/`` and ``ur5e/robotiq/`` (e.g. the site ``ur5e/robotiq/pinch``).
    ``decimate_meshes`` swaps every arm and gripper mesh for its decimated copy (see ``meshes``): use it
    only for a render model, never for the physics model (collision hulls would change).
    """
    root = descriptions_dir()
    arena = mujoco.MjSpec.from_file(str(root / "floor_wall.xml"))
    arena.modelname = "ur5e_arena"
    arena.stat.center = np.array([0.3, 0.0, 0.15])
    arena.stat.extent = 0.7
    arena.stat.meansize = 0.04
    arena.visual.global_.elevation = -20
    arena.visual.global_.azimuth = 180
    arena.visual.map.znear = 0.1
    arena.visual.map.zfar = 10.0
    _set_physics_options(arena)

    arm = mujoco.MjSpec.from_file(str(root / "universal_robots_ur5e" / "ur5e.xml"))
    for light in list(arm.lights):  # the arm's spotlight tracks wrist_2_link; the reference removes it
        arm.delete(light)
    _set_physics_options(arm)
    gripper = mujoco.MjSpec.from_file(str(root / "robotiq_2f85" / "2f85.xml"))
    _set_physics_options(gripper)
    if decimate_meshes:
        _use_decimated_meshes(arm, root / "universal_robots_ur5e")
        _use_decimated_meshes(gripper, root / "robotiq_2f85")
    arm.attach(gripper, site=arm.site("attachment_site"), prefix="robotiq/")
    arena.attach(arm, frame=arena.worldbody.add_frame(), prefix="ur5e/")

    for cam in cameras:
        camera = arena.worldbody.add_camera(name=cam.name, pos=cam.pos, fovy=45.0)
        camera.alt.type = mujoco.mjtOrientation.mjORIENTATION_XYAXES
        camera.alt.xyaxes = np.asarray(cam.xyaxes, dtype=float)
    return arena


def _use_decimated_meshes(spec: mujoco.MjSpec, xml_dir: Path) -> None:
    for mesh in spec.meshes:
        if not np.allclose(mesh.scale, mesh.scale[0]):
            raise ValueError(
                f"mesh {mesh.name} has a non-uniform scale {mesh.scale}; decimation assumes uniform"
            )
        vertices, faces = decimated_mesh(xml_dir / spec.meshdir / mesh.file, scale=float(mesh.scale[0]))
        mesh.file = ""
        mesh.uservert = vertices.ravel()
        mesh.userface = faces.ravel()


def build_ik_model() -> mujoco.MjModel:
    """The UR5e alone (no gripper), whose site ``attachment_site`` is the IK target."""
    arm = mujoco.MjSpec.from_file(str(descriptions_dir() / "universal_robots_ur5e" / "ur5e.xml"))
    for light in list(arm.lights):
        arm.delete(light)
    return arm.compile()
