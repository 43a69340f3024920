"""Triangle meshes as two arrays, with the few operations the project needs.

A :class:`TriMesh` is ``vertices`` (V x 3 float64, metres) and ``faces`` (F x 3 int, counter-
clockwise seen from outside where a mesh is closed). Meshes are written as binary PLY in the world
frame (docs/interface.md, ``meshes/NAME.ply``) and read in any format trimesh reads (that binary
layout directly, without importing trimesh).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from objnerf.errors import ObjnerfError


@dataclass
class TriMesh:
    vertices: np.ndarray
    faces: np.ndarray

    def transformed(self, rotation: np.ndarray | None = None, translation=(0.0, 0.0, 0.0)) -> "TriMesh":
        """``x -> R x + t`` applied to every vertex."""
        rotation = np.eye(3) if rotation is None else np.asarray(rotation, dtype=np.float64)
        return TriMesh(self.vertices @ rotation.T + np.asarray(translation, dtype=np.float64), self.faces.copy())

    def bounds(self) -> np.ndarray:
        """``[[x0, y0, z0], [x1, y1, z1]]``."""
        return np.stack([self.vertices.min(axis=0), self.vertices.max(axis=0)])

    def triangles(self) -> np.ndarray:
        """F x 3 x 3 corner coordinates."""
        return self.vertices[self.faces]


def merge(meshes: list[TriMesh]) -> TriMesh:
    """One mesh holding all of ``meshes`` (faces re-indexed)."""
    vertices, faces, offset = [], [], 0
    for mesh in meshes:
        vertices.append(mesh.vertices)
        faces.append(mesh.faces + offset)
        offset += len(mesh.vertices)
    return TriMesh(np.concatenate(vertices), np.concatenate(faces).astype(np.int64))


PLY_FACE = np.dtype([("n", "u1"), ("idx", "<i4", (3,))])  # a face record of write_ply: 3, then three indices


def ply_header(n_vertices: int, n_faces: int) -> bytes:
    """The header :func:`write_ply` writes."""
    return ("ply\nformat binary_little_endian 1.0\n"
            f"element vertex {n_vertices}\nproperty float x\nproperty float y\nproperty float z\n"
            f"element face {n_faces}\nproperty list uchar int vertex_indices\nend_header\n").encode("ascii")


def write_ply(path: Path, mesh: TriMesh) -> None:
    """Binary little-endian PLY with float vertices and int faces."""
    path.parent.mkdir(parents=True, exist_ok=True)
    vertices = np.ascontiguousarray(mesh.vertices, dtype="<f4")
    faces = np.empty(len(mesh.faces), dtype=PLY_FACE)
    faces["n"] = 3
    faces["idx"] = mesh.faces
    with open(path, "wb") as handle:
        handle.write(ply_header(len(vertices), len(faces)))
        handle.write(vertices.tobytes())
        handle.write(faces.tobytes())


def read_mesh(path: Path) -> TriMesh:
    """A triangle mesh from any file trimesh reads: PLY (ASCII or binary, either byte order, any
    element order and extra properties), OBJ, STL, OFF, glTF. Polygons come back as triangles and
    a scene's meshes as one; a file that holds no triangle is an error. A PLY laid out as
    :func:`write_ply` writes it is read directly: importing trimesh costs a training job 0.2 to 0.5 s."""
    mesh = read_own_ply(path)
    if mesh is None:
        mesh = read_with_trimesh(path)
    if len(mesh.faces) == 0:
        raise ObjnerfError(path, "holds no triangles")
    if not np.isfinite(mesh.vertices).all():
        raise ObjnerfError(path, "has vertices that are not finite")
    if mesh.faces.min() < 0 or mesh.faces.max() >= len(mesh.vertices):
        raise ObjnerfError(path, f"has faces whose vertex indices are not in 0 to {len(mesh.vertices) - 1}")
    return mesh


def read_own_ply(path: Path) -> TriMesh | None:
    """The mesh of a PLY file exactly in :func:`write_ply`'s layout (triangles only), as trimesh
    would read it (float64 vertices, int64 faces); None for any other file."""
    try:
        with open(path, "rb") as handle:
            head = handle.read(512)
            if not head.startswith(b"ply\nformat binary_little_endian 1.0\nelement vertex "):
                return None
            words = head.split()
            n_vertices, n_faces = int(words[6]), int(words[18])  # the counts of write_ply's header
            header = ply_header(n_vertices, n_faces)
            if head[:len(header)] != header:
                return None
            handle.seek(len(header))
            body = handle.read()
    except (OSError, ValueError, IndexError):
        return None
    if len(body) != 12 * n_vertices + PLY_FACE.itemsize * n_faces:
        return None  # truncated or longer: trimesh says what is wrong
    faces = np.frombuffer(body, dtype=PLY_FACE, count=n_faces, offset=12 * n_vertices)
    if (faces["n"] != 3).any():
        return None  # polygons: trimesh triangulates them
    vertices = np.frombuffer(body, dtype="<f4", count=3 * n_vertices).reshape(n_vertices, 3)
    return TriMesh(vertices.astype(np.float64), faces["idx"].astype(np.int64))


def read_with_trimesh(path: Path) -> TriMesh:
    import trimesh

    try:
        # process=False: the vertices as written, nothing merged or reordered
        loaded = trimesh.load(str(path), force="mesh", process=False)
    except Exception as error:  # trimesh raises whatever its parser does
        reason = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise ObjnerfError(path, f"not a mesh trimesh can read ({reason})") from None
    faces = np.asarray(getattr(loaded, "faces", np.zeros((0, 3))), dtype=np.int64)
    if faces.ndim != 2 or faces.shape[1] != 3:
        faces = np.zeros((0, 3), dtype=np.int64)
    return TriMesh(np.asarray(loaded.vertices, dtype=np.float64), faces)


def point_triangle_distance(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Exact Euclidean distance from each point (P x 3) to the nearest of the triangles (F x 3 x 3).

    For every pair it takes the closest point of the triangle (Ericson, *Real-Time Collision
    Detection*, 5.1.5): inside the face if the projection falls inside, else on an edge or a
    corner. O(P F) memory in chunks: meant for checks on hundreds of points, not for millions.
    """
    points = np.asarray(points, dtype=np.float64)
    a, b, c = (np.asarray(triangles, dtype=np.float64)[:, i] for i in range(3))
    result = np.empty(len(points))
    chunk = max(1, 2_000_000 // max(1, len(a)))
    for start in range(0, len(points), chunk):
        p = points[start:start + chunk, None, :]
        closest = _closest_on_triangles(p, a, b, c)
        result[start:start + chunk] = np.sqrt(((closest - p) ** 2).sum(-1)).min(axis=1)
    return result


def _closest_on_triangles(p, a, b, c):
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = (ab * ap).sum(-1), (ac * ap).sum(-1)
    bp = p - b
    d3, d4 = (ab * bp).sum(-1), (ac * bp).sum(-1)
    cp = p - c
    d5, d6 = (ab * cp).sum(-1), (ac * cp).sum(-1)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        v = np.where(denom != 0, vb / denom, 0.0)
        w = np.where(denom != 0, vc / denom, 0.0)
        result = a + ab * v[..., None] + ac * w[..., None]  # inside the face
        # edge regions (later assignments win only where their condition holds)
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        on_bc = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
        result = np.where(on_bc[..., None], b + (c - b) * t_bc[..., None], result)
        t_ac = d2 / (d2 - d6)
        on_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        result = np.where(on_ac[..., None], a + ac * t_ac[..., None], result)
        t_ab = d1 / (d1 - d3)
        on_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        result = np.where(on_ab[..., None], a + ab * t_ab[..., None], result)
    # corner regions
    result = np.where(((d6 >= 0) & (d5 <= d6))[..., None], c, result)
    result = np.where(((d3 >= 0) & (d4 <= d3))[..., None], b, result)
    result = np.where(((d1 <= 0) & (d2 <= 0))[..., None], a, result)
    return np.broadcast_to(result, np.broadcast_shapes(p.shape, a.shape))
