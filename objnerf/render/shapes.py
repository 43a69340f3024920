"""The procedural tabletop: the paper's four objects and the room, as plain triangle meshes.

Everything is built in numpy so that the mesh Blender renders and the ground-truth mesh we write
are the same arrays. Sizes are real-world metres; each object stands on the table top (z = 0)
with its footprint centred on the origin, and :func:`place` moves it.

The objects present the paper's four challenges:

- ``laptop``: base and opened screen, large simple planes;
- ``cup``: a small tea cup with a real cavity and a handle;
- ``bluebell``: a plant in a small pot, with thin stems, leaves and small bell flowers;
- ``book``: a closed book, covers, spine and page block.
"""

from __future__ import annotations

import numpy as np

from objnerf.mesh import TriMesh, merge

OBJECT_IDS = {"cup": 1, "laptop": 2, "book": 3, "bluebell": 4}
"""Instance id of each object, the same in every scene."""


# ----------------------------------------------------------------------------- primitives


def box(size, center=(0.0, 0.0, 0.0)) -> TriMesh:
    """An axis-aligned box of ``size`` (sx, sy, sz) centred on ``center``; 12 outward triangles."""
    half = np.asarray(size, dtype=np.float64) / 2
    corners = np.array([[x, y, z] for z in (-1, 1) for y in (-1, 1) for x in (-1, 1)], dtype=np.float64)
    faces = np.array([[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4],
                      [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]])
    return TriMesh(corners * half + np.asarray(center, dtype=np.float64), faces)


def lathe(profile, segments: int = 48) -> TriMesh:
    """Revolve a polyline ``[(r, z), ...]`` about the z axis.

    Points with r = 0 become single vertices on the axis, so a profile from the axis round to the
    axis gives a closed surface.
    """
    profile = np.asarray(profile, dtype=np.float64)
    angles = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    vertices: list[np.ndarray] = []
    rings: list[np.ndarray] = []  # vertex indices of each profile point, one per angle
    for radius, height in profile:
        start = sum(len(v) for v in vertices)
        if radius < 1e-12:
            vertices.append(np.array([[0.0, 0.0, height]]))
            rings.append(np.full(segments, start))
        else:
            vertices.append(np.stack([radius * np.cos(angles), radius * np.sin(angles),
                                      np.full(segments, height)], axis=1))
            rings.append(start + np.arange(segments))
    faces = []
    for lower, upper in zip(rings[:-1], rings[1:]):
        nxt = np.roll(np.arange(segments), -1)
        for i in range(segments):
            j = nxt[i]
            quad = [(lower[i], lower[j], upper[j]), (lower[i], upper[j], upper[i])]
            faces.extend(tri for tri in quad if len(set(tri)) == 3)
    return TriMesh(np.concatenate(vertices), np.array(faces, dtype=np.int64))


def tube(path, radius, sides: int = 8, caps: bool = True) -> TriMesh:
    """A tube of ``radius`` (scalar or one per point) along the polyline ``path`` (N x 3)."""
    path = np.asarray(path, dtype=np.float64)
    radii = np.broadcast_to(np.asarray(radius, dtype=np.float64), (len(path),))
    tangents = np.gradient(path, axis=0)
    tangents /= np.linalg.norm(tangents, axis=1, keepdims=True)
    # parallel transport of a normal keeps the tube from twisting along the path
    helper = np.array([0.0, 0.0, 1.0]) if abs(tangents[0, 2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    normal = np.cross(tangents[0], helper)
    normal /= np.linalg.norm(normal)
    angles = np.linspace(0.0, 2 * np.pi, sides, endpoint=False)
    vertices = []
    for point, tangent, r in zip(path, tangents, radii):
        normal = normal - tangent * (normal @ tangent)
        normal /= np.linalg.norm(normal)
        binormal = np.cross(tangent, normal)
        vertices.append(point + r * (np.cos(angles)[:, None] * normal + np.sin(angles)[:, None] * binormal))
    vertices = np.concatenate(vertices)
    faces = []
    for k in range(len(path) - 1):
        for i in range(sides):
            a, b = k * sides + i, k * sides + (i + 1) % sides
            faces += [(a, b, b + sides), (a, b + sides, a + sides)]
    if caps:
        for k, flip in ((0, True), (len(path) - 1, False)):
            centre = len(vertices)
            vertices = np.vstack([vertices, path[k]])
            for i in range(sides):
                a, b = k * sides + i, k * sides + (i + 1) % sides
                faces.append((centre, b, a) if flip else (centre, a, b))
    return TriMesh(vertices, np.array(faces, dtype=np.int64))


def ribbon(path, widths, up) -> TriMesh:
    """A thin two-sided strip (a leaf) along ``path`` with one width per point, lying
    perpendicular to ``up`` where it can."""
    path = np.asarray(path, dtype=np.float64)
    tangents = np.gradient(path, axis=0)
    tangents /= np.linalg.norm(tangents, axis=1, keepdims=True)
    side = np.cross(tangents, np.asarray(up, dtype=np.float64))
    side /= np.linalg.norm(side, axis=1, keepdims=True)
    half = np.asarray(widths, dtype=np.float64)[:, None] / 2
    vertices = np.concatenate([path - side * half, path + side * half])
    n = len(path)
    faces = []
    for k in range(n - 1):
        faces += [(k, k + 1, n + k + 1), (k, n + k + 1, n + k)]
    return TriMesh(vertices, np.array(faces, dtype=np.int64))


def rotation_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rotation_axis(axis, angle: float) -> np.ndarray:
    """Rodrigues' rotation about a unit ``axis``."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)


# ----------------------------------------------------------------------------- objects


def cup() -> TriMesh:
    """A tea cup, 9 cm across the rim and 6.5 cm tall, 3.5 mm walls, with a handle."""
    height, rim, foot, wall, floor = 0.065, 0.045, 0.028, 0.0035, 0.006
    outer = [(0.0, 0.0), (foot, 0.0)]
    outer += [(foot + (rim - foot) * np.sin(0.5 * np.pi * s) ** 0.8, height * s) for s in np.linspace(0.08, 1.0, 12)]
    inner = [(rim - wall, height)]
    inner += [(foot - wall + (rim - foot) * np.sin(0.5 * np.pi * s) ** 0.8, floor + (height - floor) * s)
              for s in np.linspace(0.92, 0.05, 11)]
    inner += [(0.0, floor)]
    body = lathe(outer + inner, segments=64)
    # the handle: a tube on a C-shaped arc in the xz plane, its ends sunk into the wall
    t = np.linspace(-0.42 * np.pi, 0.42 * np.pi, 24)
    arc = np.stack([rim - 0.006 + 0.021 * np.cos(t), np.zeros_like(t), 0.036 + 0.020 * np.sin(t)], axis=1)
    handle = tube(arc, 0.0045, sides=10)
    return merge([body, handle])


def laptop() -> TriMesh:
    """A 32 x 22 cm laptop: an 18 mm base with a key block and a 7 mm screen opened to 110 deg."""
    width, depth, base_h, lid_t = 0.32, 0.22, 0.018, 0.007
    base = box((width, depth, base_h), (0.0, 0.0, base_h / 2))
    keys = box((0.27, 0.10, 0.003), (0.0, 0.025, base_h + 0.0015))
    pad = box((0.09, 0.055, 0.001), (0.0, -0.065, base_h + 0.0005))
    hinge = np.array([0.0, depth / 2, base_h])
    # the lid, built lying shut in front of the hinge line, then turned open about it
    shut_lid = box((width, 0.21, lid_t), (0.0, -0.105, lid_t / 2))
    lid = shut_lid.transformed(rotation_x(-np.deg2rad(110.0)), hinge)
    return merge([base, keys, pad, lid])


def book() -> TriMesh:
    """A closed 17 x 24 x 3.5 cm hardback: two covers, a spine and a slightly inset page block."""
    w, d, h, board = 0.17, 0.24, 0.035, 0.003
    bottom = box((w, d, board), (0.0, 0.0, board / 2))
    top = box((w, d, board), (0.0, 0.0, h - board / 2))
    spine = box((board, d, h - 2 * board), (-w / 2 + board / 2, 0.0, h / 2))
    pages = box((w - board - 0.006, d - 0.008, h - 2 * board), (board / 2 - 0.003 + 0.0005, 0.0, h / 2))
    return merge([bottom, top, spine, pages])


def bluebell() -> TriMesh:
    """A bluebell in a small pot: 7 arching stems of 1.6 mm, bells of 1.2 cm hanging along them,
    and strap-like leaves. The shape is fixed (its own seed), not drawn per run."""
    rng = np.random.default_rng(20220601)
    parts = [lathe([(0.0, 0.0), (0.030, 0.0), (0.038, 0.055), (0.040, 0.055), (0.040, 0.060),
                    (0.034, 0.060), (0.034, 0.050), (0.0, 0.050)], segments=40)]  # pot with soil
    bell_profile = [(0.0, 0.0), (0.0025, -0.001), (0.004, -0.005), (0.0045, -0.009), (0.0065, -0.013),
                    (0.0058, -0.0133), (0.0038, -0.0095), (0.0032, -0.0055), (0.0015, -0.002), (0.0, -0.0012)]
    bell = lathe(bell_profile, segments=12)
    for k in range(7):
        azimuth = 2 * np.pi * k / 7 + rng.uniform(-0.3, 0.3)
        height = rng.uniform(0.17, 0.24)
        lean = rng.uniform(0.03, 0.06)
        s = np.linspace(0.0, 1.0, 20)
        direction = np.array([np.cos(azimuth), np.sin(azimuth), 0.0])
        stem = (np.array([0.0, 0.0, 0.05]) + direction * (0.012 * (k % 3) / 2)
                + np.outer(s, [0.0, 0.0, height]) + np.outer(lean * s ** 2, direction))
        # the tip arches over; bells hang from its upper part
        tip = stem[-1] + np.outer(np.linspace(0, 1, 8)[1:] * 0.035, direction) - np.outer(
            np.linspace(0, 1, 8)[1:] ** 2 * 0.02, [0.0, 0.0, 1.0])
        stem = np.concatenate([stem, tip])
        parts.append(tube(stem, 0.0008, sides=6))
        for j in range(3):
            anchor = stem[-1 - 3 * j]
            parts.append(bell.transformed(rotation_z(rng.uniform(0, np.pi)), anchor - [0.0, 0.0, 0.001]))
    for k in range(6):
        azimuth = 2 * np.pi * k / 6 + 0.4
        direction = np.array([np.cos(azimuth), np.sin(azimuth), 0.0])
        length = rng.uniform(0.10, 0.15)
        s = np.linspace(0.0, 1.0, 14)
        path = np.array([0.0, 0.0, 0.052]) + np.outer(s * length * 0.55, direction) + np.outer(
            length * (0.9 * s - 0.55 * s ** 2), [0.0, 0.0, 1.0])
        widths = 0.011 * np.sin(np.pi * np.clip(s, 0.05, 0.95)) ** 0.6
        parts.append(ribbon(path, widths, up=np.cross(direction, [0.0, 0.0, 1.0])))
    return merge(parts)


OBJECT_BUILDERS = {"cup": cup, "laptop": laptop, "book": book, "bluebell": bluebell}


# ----------------------------------------------------------------------------- scenes

TABLE_SIZE = (1.6, 1.0, 0.04)
TABLE_HEIGHT = 0.75
ROOM_HALF = 2.5
ROOM_HEIGHT = 2.6

DIORAMA_LAYOUT = {
    # name: (x, y, heading in degrees); the constrained path runs along -y, in front
    "laptop": (-0.02, 0.14, 8.0),
    "book": (0.24, 0.02, -24.0),
    "cup": (0.02, -0.10, 35.0),
    "bluebell": (-0.24, -0.04, 0.0),
}


def place(mesh: TriMesh, x: float, y: float, heading_deg: float) -> TriMesh:
    return mesh.transformed(rotation_z(np.deg2rad(heading_deg)), (x, y, 0.0))


def scene_objects(kind: str, names: list[str]) -> dict[str, TriMesh]:
    """World-frame meshes of the objects of interest of a ``single`` or ``diorama`` scene."""
    if kind == "single":
        (name,) = names
        return {name: place(OBJECT_BUILDERS[name](), 0.0, 0.0, 20.0)}
    return {name: place(OBJECT_BUILDERS[name](), *DIORAMA_LAYOUT[name]) for name in names}


def room() -> dict[str, TriMesh]:
    """The table (top at z = 0) with legs, the floor and four walls, no ceiling (so the sky lights
    the room and no shadow is pure black)."""
    tw, td, tt = TABLE_SIZE
    legs = [box((0.05, 0.05, TABLE_HEIGHT - tt), (sx * (tw / 2 - 0.06), sy * (td / 2 - 0.06), -tt - (TABLE_HEIGHT - tt) / 2))
            for sx in (-1, 1) for sy in (-1, 1)]
    table = merge([box(TABLE_SIZE, (0.0, 0.0, -tt / 2)), *legs])
    floor_z = -TABLE_HEIGHT
    floor = box((2 * ROOM_HALF, 2 * ROOM_HALF, 0.02), (0.0, 0.0, floor_z - 0.01))
    walls = merge([
        box((2 * ROOM_HALF, 0.02, ROOM_HEIGHT), (0.0, sy * ROOM_HALF, floor_z + ROOM_HEIGHT / 2)) for sy in (-1, 1)
    ] + [
        box((0.02, 2 * ROOM_HALF, ROOM_HEIGHT), (sx * ROOM_HALF, 0.0, floor_z + ROOM_HEIGHT / 2)) for sx in (-1, 1)
    ])
    return {"table": table, "floor": floor, "walls": walls}
