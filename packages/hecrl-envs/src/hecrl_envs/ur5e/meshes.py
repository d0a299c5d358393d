"""Reproducible, cached decimation of the arm's visual meshes for the fast render mode.

Software rendering (Mesa llvmpipe) spends most of a frame on the UR5e and 2F-85 visual meshes
(185k triangles). The fast render mode draws the same scene from a *render model* whose meshes are
quadric-decimated copies of the original asset files. The physics model is never changed, so
simulation is identical in every render mode.

Decimation is deterministic (``fast_simplification`` on the original vertices and faces) and cached
on disk, keyed by the source file's content hash and the decimation settings, so it runs once per
machine. The cache lives in ``$HECRL_CACHE_DIR`` (default ``~/.cache/hecrl``).
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path

import numpy as np

# Keep this fraction of each mesh's triangles, but never fewer than MIN_FACES: small parts
# (finger pads) stay as they are. 0.16 takes the arm and gripper from 185k to about 20k faces.
KEEP_FRACTION = 0.16
MIN_FACES = 200
# Vertices closer than this are welded before simplifying. The asset meshes have seams of
# near-coincident vertices; left open, they stop the quadric simplifier (and it then eats whole parts).
WELD_METRES = 0.0005
_CACHE_VERSION = 1


def cache_dir() -> Path:
    """Where decimated meshes are cached (``$HECRL_CACHE_DIR`` or ``~/.cache/hecrl``)."""
    root = os.environ.get("HECRL_CACHE_DIR") or Path.home() / ".cache" / "hecrl"
    return Path(root) / "decimated-meshes"


def read_mesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) float64 and triangles (F, 3) int64 of an OBJ or binary STL file.

    Coincident vertices are merged so that the simplifier sees a connected surface.
    """
    suffix = path.suffix.lower()
    if suffix == ".stl":
        vertices, faces = _read_binary_stl(path)
    elif suffix == ".obj":
        vertices, faces = _read_obj(path)
    else:
        raise ValueError(f"cannot read mesh {path}: expected an .obj or .stl file")
    unique, inverse = np.unique(vertices, axis=0, return_inverse=True)
    faces = inverse.reshape(-1)[faces]
    keep = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    return unique, faces[keep]


def _read_binary_stl(path: Path) -> tuple[np.ndarray, np.ndarray]:
    raw = path.read_bytes()
    count = int(np.frombuffer(raw, dtype="<u4", count=1, offset=80)[0])
    if len(raw) != 84 + 50 * count:
        raise ValueError(f"{path} is not a binary STL file (size does not match {count} triangles)")
    record = np.dtype([("normal", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")])
    triangles = np.frombuffer(raw, dtype=record, count=count, offset=84)["v"].astype(np.float64)
    return triangles.reshape(-1, 3), np.arange(3 * count).reshape(-1, 3)


def _read_obj(path: Path) -> tuple[np.ndarray, np.ndarray]:
    vertices, faces = [], []
    with path.open() as f:
        for line in f:
            if line.startswith("v "):
                vertices.append([float(x) for x in line.split()[1:4]])
            elif line.startswith("f "):
                corners = [int(token.split("/")[0]) for token in line.split()[1:]]
                corners = [c - 1 if c > 0 else len(vertices) + c for c in corners]
                faces.extend([corners[0], corners[i], corners[i + 1]] for i in range(1, len(corners) - 1))
    return np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64)


def weld_vertices(vertices: np.ndarray, faces: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices in the same grid cell of size ``cell`` (at their mean); drop degenerate faces."""
    _, inverse = np.unique(np.round(vertices / cell).astype(np.int64), axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    counts = np.bincount(inverse)
    welded = np.zeros((len(counts), 3))
    np.add.at(welded, inverse, vertices)
    welded /= counts[:, None]
    faces = inverse[faces]
    keep = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    return welded, faces[keep]


def decimated_mesh(path: Path, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Decimated vertices (V, 3) float32 and faces (F, 3) int32 for a mesh file, from the cache if there.

    ``scale`` is the mesh's MJCF scale (file units to metres); the output stays in file units.
    """
    import fast_simplification

    digest = hashlib.sha256(path.read_bytes()).hexdigest()[:16]
    settings = f"keep{KEEP_FRACTION}-min{MIN_FACES}-weld{WELD_METRES}-scale{scale}-v{_CACHE_VERSION}"
    cached = cache_dir() / f"{path.stem}-{digest}-{settings}.npz"
    if cached.is_file():
        with np.load(cached) as stored:
            return stored["vertices"], stored["faces"]

    vertices, faces = weld_vertices(*read_mesh(path), cell=WELD_METRES / scale)
    target = max(MIN_FACES, int(round(KEEP_FRACTION * len(faces))))
    if target < len(faces):
        vertices, faces = fast_simplification.simplify(
            vertices, faces, target_reduction=1 - target / len(faces)
        )
    vertices, faces = np.asarray(vertices, np.float32), np.asarray(faces, np.int32)

    cached.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=cached.parent, suffix=".tmp.npz")  # write then rename: never a torn file
    with os.fdopen(fd, "wb") as f:
        np.savez(f, vertices=vertices, faces=faces)
    os.replace(tmp, cached)
    return vertices, faces
