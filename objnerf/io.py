"""File I/O shared by every stage: images, depth, instance maps, JSON, and atomic folders.

Stages write their output folder completely or not at all (docs/interface.md): everything goes into
a hidden sibling folder first and is renamed into place only once it is whole. A sibling, so that
a relative path from the final folder to some other folder is the same string from the temporary
one, and so that the rename stays on one file system.
"""

from __future__ import annotations

import json
import os
import shutil
import struct
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from objnerf.errors import ObjnerfError

cv2.setNumThreads(1)  # stages parallelise across jobs; OpenCV's own pool only oversubscribes

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
PNG_COLOR_TYPES = {0: "grey", 2: "RGB", 3: "palette", 4: "grey+alpha", 6: "RGBA"}


def png_header(path: Path) -> tuple[int, int, int, str]:
    """Read ``(width, height, bit_depth, colour_type)`` from a PNG's IHDR chunk, without decoding.

    >>> # a 640x480 8-bit RGB image gives (640, 480, 8, "RGB")
    """
    with open(path, "rb") as handle:
        head = handle.read(26)
    if len(head) < 26 or head[:8] != PNG_SIGNATURE or head[12:16] != b"IHDR":
        raise ObjnerfError(path, "not a PNG file")
    width, height, bit_depth, colour = struct.unpack(">IIBB", head[16:26])
    return width, height, bit_depth, PNG_COLOR_TYPES.get(colour, f"type {colour}")


def read_rgb(path: Path) -> np.ndarray:
    """An 8-bit PNG as ``uint8`` H x W x 3 in RGB order (alpha dropped)."""
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise ObjnerfError(path, "cannot be read as an image")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)  # the channels reversed, several times faster than numpy's copy


def write_rgb(path: Path, rgb: np.ndarray) -> None:
    """Write ``uint8`` H x W x 3 RGB as PNG."""
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"write_rgb wants uint8 HxWx3, got {rgb.dtype} {rgb.shape}")
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), np.ascontiguousarray(rgb[:, :, ::-1])):
        raise OSError(f"{path}: could not write PNG")


def read_instances(path: Path) -> np.ndarray:
    """A single-channel 16-bit PNG of instance ids as ``uint16`` H x W."""
    ids = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if ids is None:
        raise ObjnerfError(path, "cannot be read as an image")
    if ids.dtype != np.uint16 or ids.ndim != 2:
        raise ObjnerfError(path, f"instance map must be single-channel uint16, got {ids.dtype} with shape {ids.shape}")
    return ids


def write_instances(path: Path, ids: np.ndarray) -> None:
    if ids.dtype != np.uint16 or ids.ndim != 2:
        raise ValueError(f"write_instances wants uint16 HxW, got {ids.dtype} {ids.shape}")
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), ids):
        raise OSError(f"{path}: could not write PNG")


def read_mask(path: Path) -> np.ndarray:
    """A single-channel 8-bit PNG mask as ``bool`` H x W (255 = inside, 0 = outside)."""
    mask = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if mask is None:
        raise ObjnerfError(path, "cannot be read as an image")
    if mask.dtype != np.uint8 or mask.ndim != 2:
        raise ObjnerfError(path, f"mask must be single-channel uint8, got {mask.dtype} with shape {mask.shape}")
    return mask >= 128


def write_mask(path: Path, mask: np.ndarray) -> None:
    """Write a ``bool`` H x W mask as an 8-bit PNG (255 = inside)."""
    if mask.dtype != np.bool_ or mask.ndim != 2:
        raise ValueError(f"write_mask wants bool HxW, got {mask.dtype} {mask.shape}")
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), mask.astype(np.uint8) * 255):
        raise OSError(f"{path}: could not write PNG")


def read_depth(path: Path) -> np.ndarray:
    """A ``.npy`` z-depth map: ``float32`` H x W metres, 0 where unknown."""
    try:
        depth = np.load(path, allow_pickle=False)
    except (ValueError, OSError) as err:
        raise ObjnerfError(path, f"cannot be read as a .npy array ({err})") from None
    return depth


def write_depth(path: Path, depth: np.ndarray) -> None:
    if depth.dtype != np.float32 or depth.ndim != 2:
        raise ValueError(f"write_depth wants float32 HxW, got {depth.dtype} {depth.shape}")
    path.parent.mkdir(parents=True, exist_ok=True)
    np.save(path, depth, allow_pickle=False)


def read_json(path: Path) -> Any:
    try:
        with open(path) as handle:
            return json.load(handle)
    except FileNotFoundError:
        raise ObjnerfError(path, "file not found") from None
    except json.JSONDecodeError as err:
        raise ObjnerfError(path, f"not valid JSON (line {err.lineno}: {err.msg})") from None


def write_json(path: Path, data: Any) -> None:
    """Write JSON via a temporary file and a rename, so a reader never sees half of it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(f".{path.name}.partial")  # a fixed name: a rerun overwrites a killed write
    with open(partial, "w") as handle:
        json.dump(data, handle, indent=2, default=_json_default)
        handle.write("\n")
    os.replace(partial, path)


def _json_default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def check_output_dir(out_dir: Path, marker: str) -> None:
    """Refuse to replace a non-empty folder that this project did not write.

    A folder holding ``marker`` (``transforms.json`` for a dataset, ``metrics.json`` for a training
    run) is a previous output of the same stage and may be replaced; anything else might be a
    user's data.
    """
    out_dir = Path(out_dir)
    if out_dir.exists():
        if not out_dir.is_dir():
            raise ObjnerfError("out_dir", f"{out_dir} exists and is not a folder")
        if any(out_dir.iterdir()) and not (out_dir / marker).exists():
            raise ObjnerfError("out_dir", f"{out_dir} is a non-empty folder without {marker}; refusing to replace it")
    parent = out_dir.absolute().parent
    probe = parent
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir():
        raise ObjnerfError("out_dir", f"{out_dir} cannot be created: {probe} is not a folder")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise ObjnerfError("out_dir", f"{out_dir} cannot be created: {probe} is not writable")


def staging_siblings(out_dir: Path) -> list[Path]:
    """What writers of ``out_dir`` leave beside it while they work: ``.NAME.partial`` (files and
    folders being written), ``.NAME.old`` (the previous output during its swap), and the same with
    a token in the middle (``.NAME.x.partial``, from older versions and half-written checkpoints).
    None of it survives a finished write; what a killed writer left is stale.

    >>> names = [".run.partial", ".run.old", ".run.checkpoint.pt.partial", ".run.checkpoint.pt", "run", ".runs.partial"]
    >>> sorted(name for name in names if is_staging_sibling("run", name))
    ['.run.checkpoint.pt.partial', '.run.old', '.run.partial']
    """
    parent = Path(out_dir).absolute().parent
    if not parent.is_dir():
        return []
    return sorted(entry for entry in parent.iterdir() if is_staging_sibling(Path(out_dir).name, entry.name))


def is_staging_sibling(name: str, entry: str) -> bool:
    return entry.startswith(f".{name}.") and entry.endswith((".partial", ".old"))


def remove_stale_staging(out_dir: Path) -> None:
    """Remove what a killed writer of ``out_dir`` left beside it (:func:`staging_siblings`). Only
    one writer works on one output at a time (the workflow runs one job per output)."""
    for entry in staging_siblings(out_dir):
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry, ignore_errors=True)
        else:
            entry.unlink(missing_ok=True)


class StagedDir:
    """A hidden sibling of ``out_dir`` that replaces ``out_dir`` whole when the block succeeds.

    On an exception the staging folder is removed and ``out_dir`` is left as it was::

        with StagedDir(out_dir, marker="metrics.json") as staging:
            write_json(staging.path / "metrics.json", metrics)

    The sibling's name is fixed (``.NAME.partial``), and entering the block first removes what
    an earlier, killed writer left (:func:`remove_stale_staging`), so a rerun cleans up after a
    kill at any moment.
    """

    def __init__(self, out_dir: Path | str, marker: str):
        self.out_dir = Path(out_dir).absolute()
        self.marker = marker
        check_output_dir(self.out_dir, marker)
        self.path = self.out_dir.with_name(f".{self.out_dir.name}.partial")

    def __enter__(self) -> "StagedDir":
        self.out_dir.parent.mkdir(parents=True, exist_ok=True)
        remove_stale_staging(self.out_dir)
        self.path.mkdir()
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is not None:
            self.abort()
            return False
        self.publish()
        return False

    def abort(self) -> None:
        shutil.rmtree(self.path, ignore_errors=True)

    def publish(self) -> None:
        retired = self.out_dir.with_name(f".{self.out_dir.name}.old")
        if self.out_dir.exists():
            os.rename(self.out_dir, retired)
        os.rename(self.path, self.out_dir)
        shutil.rmtree(retired, ignore_errors=True)
