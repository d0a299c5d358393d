"""Decimated visual meshes: reproducible, cached, much smaller, and the same shape."""

import numpy as np

from hecrl_envs.ur5e import meshes
from hecrl_envs.ur5e.assets import descriptions_dir


def test_decimation_is_reproducible_and_cached(tmp_path, monkeypatch):
    monkeypatch.setenv("HECRL_CACHE_DIR", str(tmp_path))
    path = descriptions_dir() / "universal_robots_ur5e" / "assets" / "forearm_2.obj"
    original, original_faces = meshes.read_mesh(path)
    v1, f1 = meshes.decimated_mesh(path)
    assert len(list(tmp_path.rglob("*.npz"))) == 1
    v2, f2 = meshes.decimated_mesh(path)  # from the cache
    monkeypatch.setenv("HECRL_CACHE_DIR", str(tmp_path / "fresh"))
    v3, f3 = meshes.decimated_mesh(path)  # computed again from scratch
    np.testing.assert_array_equal(v1, v2)
    np.testing.assert_array_equal(v1, v3)
    np.testing.assert_array_equal(f1, f3)
    assert len(f1) < 0.25 * len(original_faces)
    used = v1[np.unique(f1)]
    np.testing.assert_allclose(used.min(0), original.min(0), atol=0.006)
    np.testing.assert_allclose(used.max(0), original.max(0), atol=0.006)


def test_stl_meshes_are_read_in_file_units():
    vertices, faces = meshes.read_mesh(descriptions_dir() / "robotiq_2f85" / "assets" / "pad.stl")
    assert faces.max() < len(vertices) and len(faces) > 100
    assert 10 < np.ptp(vertices, axis=0).max() < 100  # millimetres (the MJCF scales by 0.001)
