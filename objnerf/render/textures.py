"""Crisp, high-contrast procedural textures, so that SIFT finds features everywhere.

Measured here: plain or blurry procedural textures gave about 100 SIFT keypoints a frame and no
structure-from-motion model; sharp-edged shapes of many sizes and contrasting colours gave a full
reconstruction. So each texture is a few hundred hard-edged discs, boxes and strokes, drawn
without anti-aliasing over a base colour, from a palette per surface.
"""

from __future__ import annotations

import cv2
import numpy as np

PALETTES = {
    # (base colour, accent colours), sRGB in [0, 1]
    "cup": ((0.93, 0.92, 0.88), ((0.10, 0.25, 0.65), (0.75, 0.15, 0.12), (0.12, 0.12, 0.14), (0.95, 0.75, 0.20))),
    "laptop": ((0.55, 0.57, 0.60), ((0.08, 0.08, 0.09), (0.90, 0.90, 0.92), (0.20, 0.45, 0.75), (0.85, 0.40, 0.10))),
    "book": ((0.60, 0.12, 0.10), ((0.95, 0.85, 0.55), (0.08, 0.08, 0.12), (0.92, 0.92, 0.90), (0.15, 0.40, 0.30))),
    "bluebell": ((0.20, 0.45, 0.18), ((0.30, 0.30, 0.85), (0.85, 0.88, 0.95), (0.08, 0.20, 0.06), (0.55, 0.35, 0.20))),
    "table": ((0.62, 0.45, 0.28), ((0.30, 0.18, 0.08), (0.88, 0.78, 0.60), (0.12, 0.08, 0.05), (0.75, 0.60, 0.40))),
    "floor": ((0.45, 0.45, 0.48), ((0.15, 0.15, 0.18), (0.85, 0.85, 0.82), (0.55, 0.25, 0.20), (0.25, 0.35, 0.55))),
    "walls": ((0.80, 0.78, 0.72), ((0.25, 0.30, 0.40), (0.60, 0.20, 0.18), (0.95, 0.95, 0.93), (0.20, 0.20, 0.20))),
}


def make_texture(size: int, seed: int, palette: str) -> np.ndarray:
    """A ``size`` x ``size`` x 3 float texture in [0, 1] (sRGB), tileable enough for box mapping.

    Shape sizes run from 1/80 to 1/10 of the tile: mid-frequency at the scales the cameras see.
    """
    base, accents = PALETTES[palette]
    rng = np.random.default_rng(seed)
    image = np.empty((size, size, 3), dtype=np.uint8)
    image[:] = np.round(np.array(base) * 255)
    colours = [tuple(int(round(c * 255)) for c in accent) for accent in accents]
    n_shapes = 500
    for _ in range(n_shapes):
        colour = colours[rng.integers(len(colours))]
        scale = size * np.exp(rng.uniform(np.log(1 / 80), np.log(1 / 10)))
        x, y = (int(v) for v in rng.integers(0, size, 2))
        kind = rng.integers(3)
        if kind == 0:
            cv2.circle(image, (x, y), max(1, int(scale / 2)), colour, thickness=-1, lineType=cv2.LINE_8)
        elif kind == 1:
            w, h = (max(1, int(scale * f)) for f in rng.uniform(0.4, 1.0, 2))
            cv2.rectangle(image, (x, y), (x + w, y + h), colour, thickness=-1, lineType=cv2.LINE_8)
        else:
            angle = rng.uniform(0, np.pi)
            dx, dy = int(scale * np.cos(angle)), int(scale * np.sin(angle))
            cv2.line(image, (x - dx, y - dy), (x + dx, y + dy), colour, thickness=max(1, int(scale / 6)),
                     lineType=cv2.LINE_8)
    return image.astype(np.float32) / 255.0
