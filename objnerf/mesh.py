"""Triangle meshes as two arrays, with the few operations the project needs.

A :class:`TriMesh` is ``vertices`` (V x 3 float64, metres) and ``faces`` (F x 3 int, counter-
clockwise seen from outside where a mesh is closed). Ground-truth meshes are written as binary
PLY in the world frame (docs/interface.md, ``meshes/NAME.ply``).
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


def write_ply(path: Path, mesh: TriMesh) -> None:
    """Binary little-endian PLY with float vertices and int faces."""
    path.parent.mkdir(parents=True, exist_ok=True)
    vertices = np.ascontiguousarray(mesh.vertices, dtype="<f4")
    faces = np.empty(len(mesh.faces), dtype=[("n", "u1"), ("idx", "<i4", (3,))])
    faces["n"] = 3
    faces["idx"] = mesh.faces
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {len(vertices)}\nproperty float x\nproperty float y\nproperty float z\n"
              f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n")
    with open(path, "wb") as handle:
        handle.write(header.encode("ascii"))
        handle.write(vertices.tobytes())
        handle.write(faces.tobytes())


def read_ply(path: Path) -> TriMesh:
    """Read what :func:`write_ply` writes (binary little-endian, triangles only)."""
    with open(path, "rb") as handle:
        if handle.readline().strip() != b"ply":
            raise ObjnerfError(path, "not a PLY file")
        n_vertices = n_faces = None
        fmt = None
        while True:
            line = handle.readline()
            if not line:
                raise ObjnerfError(path, "PLY header has no end_header")
            words = line.split()
            if words[:1] == [b"format"]:
                fmt = words[1]
            elif words[:2] == [b"element", b"vertex"]:
                n_vertices = int(words[2])
            elif words[:2] == [b"element", b"face"]:
                n_faces = int(words[2])
            elif words[:1] == [b"end_header"]:
                break
        if fmt != b"binary_little_endian" or n_vertices is None or n_faces is None:
            raise ObjnerfError(path, "only binary little-endian PLY with vertices and faces is supported")
        vertices = np.frombuffer(handle.read(12 * n_vertices), dtype="<f4").reshape(n_vertices, 3)
        faces = np.frombuffer(handle.read(13 * n_faces), dtype=[("n", "u1"), ("idx", "<i4", (3,))])
    if np.any(faces["n"] != 3):
        raise ObjnerfError(path, "only triangle faces are supported")
    return TriMesh(vertices.astype(np.float64), faces["idx"].astype(np.int64))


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
