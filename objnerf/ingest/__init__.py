"""Datasets from other tools' captures (``python -m objnerf.ingest``) and back (``objnerf.export``).

A capture is what a user brings: images with camera poses and intrinsics (a COLMAP model or a
nerfstudio ``transforms.json``), one instance map per image from any segmenter, optionally depth.
Ingest turns it into a dataset folder of docs/interface.md:

1. :mod:`~objnerf.ingest.capture` reads the poses and cameras into one convention
   (camera-to-world, OpenGL axes);
2. :mod:`~objnerf.ingest.cameras` resamples every image, mask and depth map into one pinhole
   camera without distortion (nearest neighbour for masks and depth);
3. :mod:`~objnerf.ingest.scale` checks the world against the depth maps and makes it metric;
4. :mod:`~objnerf.ingest.boxes` finds each object's box from its masked depth or SfM points.
"""
