"""The dataset format (docs/interface.md, "Dataset folder"): round trip, every validation rule, the
atomic writer, and nerfstudio's field layout."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from objnerf import io
from objnerf.dataset import DatasetWriter, derive, load_dataset
from objnerf.errors import DatasetError, ObjnerfError
from tests.conftest import write_tiny_dataset


def edit_json(root: Path, change) -> None:
    path = root / "transforms.json"
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))


def test_round_trip(tiny_dataset: Path, tmp_path: Path):
    first = load_dataset(tiny_dataset)
    assert [f.split for f in first.frames] == ["train", "train", "test"]
    assert first.intrinsics.w == 8 and first.intrinsics.fl_x == 10.0
    assert first.object_named("book").id == 2
    # a derived dataset elsewhere reuses the source's files through relative paths
    with DatasetWriter(tmp_path / "derived") as writer:
        writer.commit(derive(first, writer.out_dir, stage={"stage": "poses"}))
    second = load_dataset(tmp_path / "derived")
    raw = json.loads((tmp_path / "derived" / "transforms.json").read_text())
    assert raw["frames"][0]["file_path"] == "../tiny/images/0000.png"
    for a, b in zip(first.frames, second.frames):
        assert a.image_path == b.image_path and a.instance_path == b.instance_path
        np.testing.assert_array_equal(a.transform_matrix, b.transform_matrix)
    assert [p["stage"] for p in second.provenance] == ["test", "poses"]
    for a, b in zip(first.objects, second.objects):
        np.testing.assert_array_equal(a.aabb, b.aabb)
        np.testing.assert_array_equal(a.aabb_tight, b.aabb_tight)


def _rotate_scale(data):
    data["frames"][0]["transform_matrix"][0][0] += 0.5


def _reflect(data):
    matrix = np.array(data["frames"][1]["transform_matrix"])
    matrix[:3, 0] *= -1
    data["frames"][1]["transform_matrix"] = matrix.tolist()


def _set(path: list, value):
    def change(data):
        target = data
        for key in path[:-1]:
            target = target[key]
        target[path[-1]] = value
    return change


def _delete(path: list):
    def change(data):
        target = data
        for key in path[:-1]:
            target = target[key]
        del target[path[-1]]
    return change


JSON_CASES = {
    "missing focal length": (_delete(["fl_x"]), ["fl_x", "missing"]),
    "non-integer width": (_set(["w"], 8.5), ["w", "integer"]),
    "zero height": (_set(["h"], 0), ["h", "positive"]),
    "distortion": (_set(["k1"], 0.1), ["k1", "distortion"]),
    "unknown camera model": (_set(["camera_model"], "FISHEYE"), ["camera_model", "OPENCV"]),
    "no frames": (_set(["frames"], []), ["frames", "non-empty"]),
    "matrix not 4x4": (_set(["frames", 0, "transform_matrix"], [[1, 0, 0], [0, 1, 0], [0, 0, 1]]), ["frames[0].transform_matrix", "4x4"]),
    "scaled rotation": (_rotate_scale, ["frames[0].transform_matrix", "orthonormal"]),
    "reflection": (_reflect, ["frames[1].transform_matrix", "determinant"]),
    "bad last row": (_set(["frames", 2, "gt_transform_matrix", 3], [0, 0, 1, 1]), ["frames[2].gt_transform_matrix", "last row"]),
    "bad split": (_set(["frames", 1, "split"], "val"), ["frames[1].split", "train, test"]),
    "missing image path": (_delete(["frames", 0, "file_path"]), ["frames[0].file_path", "missing"]),
    "aabb malformed": (_set(["objects", 0, "aabb"], [[0, 0], [1, 1]]), ["objects[0].aabb", "[[x0, y0, z0], [x1, y1, z1]]"]),
    "aabb inverted": (_set(["objects", 0, "aabb"], [[1, 1, 1], [0, 0, 0]]), ["objects[0].aabb", "below the maximum"]),
    "aabb misses tight": (_set(["objects", 1, "aabb"], [[0.4, -0.2, 0.0], [0.7, 0.2, 0.1]]), ["objects[1].aabb", "enclose aabb_tight"]),
    "duplicate id": (_set(["objects", 1, "id"], 1), ["objects[1].id", "twice"]),
    "duplicate name": (_set(["objects", 1, "name"], "cup"), ["objects[1].name", "twice"]),
    "id zero": (_set(["objects", 0, "id"], 0), ["objects[0].id", "positive"]),
    "id too large": (_set(["objects", 0, "id"], 70000), ["objects[0].id", "uint16"]),
    "image file missing": (_set(["frames", 1, "file_path"], "images/9999.png"), ["frames[1].file_path", "file not found"]),
    "depth file missing": (_set(["frames", 0, "depth_file_path"], "depth/nope.npy"), ["frames[0].depth_file_path", "file not found"]),
    "instance file missing": (_set(["frames", 2, "gt_instance_path"], "instances/nope.png"), ["frames[2].gt_instance_path", "file not found"]),
}


@pytest.mark.parametrize("case", sorted(JSON_CASES))
def test_bad_transforms_json(tiny_dataset: Path, case: str):
    change, expected = JSON_CASES[case]
    edit_json(tiny_dataset, change)
    with pytest.raises(DatasetError) as info:
        load_dataset(tiny_dataset)
    message = str(info.value)
    assert "\n" not in message
    assert "transforms.json" in message
    for text in expected:
        assert text in message, f"{text!r} not in {message!r}"


def _write_grey16(path: Path):
    io.write_instances(path, np.zeros((6, 8), np.uint16))


FILE_CASES = {
    "image wrong size": (lambda r: io.write_rgb(r / "images/0001.png", np.zeros((5, 8, 3), np.uint8)),
                         "images/0001.png", ["8x5", "w=8, h=6"]),
    "image 16-bit": (lambda r: _write_grey16(r / "images/0000.png"), "images/0000.png", ["8-bit RGB"]),
    "image not a png": (lambda r: (r / "images/0000.png").write_bytes(b"hello"), "images/0000.png", ["not a PNG"]),
    "depth wrong size": (lambda r: np.save(r / "depth/0002.npy", np.ones((6, 9), np.float32)), "depth/0002.npy", ["w=8, h=6"]),
    "depth float64": (lambda r: np.save(r / "depth/0000.npy", np.ones((6, 8))), "depth/0000.npy", ["float32"]),
    "depth negative": (lambda r: np.save(r / "depth/0001.npy", -np.ones((6, 8), np.float32)), "depth/0001.npy", [">= 0"]),
    "depth nan": (lambda r: np.save(r / "depth/0001.npy", np.full((6, 8), np.nan, np.float32)), "depth/0001.npy", ["finite"]),
    "depth unreadable": (lambda r: (r / "depth/0001.npy").write_bytes(b"junk"), "depth/0001.npy", [".npy"]),
    "instances wrong size": (lambda r: io.write_instances(r / "instances/0001.png", np.zeros((6, 7), np.uint16)),
                             "instances/0001.png", ["7x6", "w=8, h=6"]),
    "instances 8-bit": (lambda r: io.write_rgb(r / "instances/0000.png", np.zeros((6, 8, 3), np.uint8)),
                        "instances/0000.png", ["uint16"]),
    "undeclared id": (lambda r: io.write_instances(r / "instances/0002.png", np.full((6, 8), 7, np.uint16)),
                      "instances/0002.png", ["[7]", "not declared"]),
}


@pytest.mark.parametrize("case", sorted(FILE_CASES))
def test_bad_files(tiny_dataset: Path, case: str):
    corrupt, file, expected = FILE_CASES[case]
    corrupt(tiny_dataset)
    with pytest.raises(ObjnerfError) as info:
        load_dataset(tiny_dataset)
    message = str(info.value)
    assert "\n" not in message
    assert file in message, f"{file!r} not in {message!r}"
    for text in expected:
        assert text in message, f"{text!r} not in {message!r}"


def test_not_a_dataset(tmp_path: Path):
    with pytest.raises(DatasetError, match="transforms.json: file not found"):
        load_dataset(tmp_path)
    (tmp_path / "transforms.json").write_text("{oops")
    with pytest.raises(ObjnerfError, match="not valid JSON"):
        load_dataset(tmp_path)


def _siblings(path: Path) -> list[str]:
    return sorted(p.name for p in path.parent.iterdir()) if path.parent.exists() else []


def test_writer_leaves_nothing_on_error(tmp_path: Path):
    out = tmp_path / "out"
    with pytest.raises(RuntimeError, match="boom"):
        with DatasetWriter(out) as writer:
            io.write_rgb(writer.staged("images/0000.png"), np.zeros((6, 8, 3), np.uint8))
            raise RuntimeError("boom")
    assert _siblings(out) == []


def test_writer_validates_before_publishing(tiny_dataset: Path, tmp_path: Path):
    source = load_dataset(tiny_dataset)
    source.frames[0].image_path = tiny_dataset / "images" / "missing.png"
    out = tmp_path / "out"
    with pytest.raises(DatasetError, match="file not found"):
        with DatasetWriter(out) as writer:
            writer.commit(derive(source, writer.out_dir))
    assert not out.exists() and not any(p.name.startswith(".out") for p in tmp_path.iterdir())


def test_writer_without_commit_writes_nothing(tmp_path: Path):
    out = tmp_path / "out"
    with pytest.raises(RuntimeError, match="without commit"):
        with DatasetWriter(out):
            pass
    assert _siblings(out) == []


def test_writer_replaces_a_previous_dataset_whole(tmp_path: Path):
    out = write_tiny_dataset(tmp_path / "data", n_frames=4)
    (out / "report.json").write_text("{}")
    write_tiny_dataset(out, n_frames=2)
    assert len(load_dataset(out).frames) == 2
    assert not (out / "images" / "0003.png").exists(), "files of the old dataset must not survive"
    assert not (out / "report.json").exists()
    assert _siblings(out) == ["data"]


def test_writer_refuses_to_clobber_foreign_folder(tmp_path: Path):
    precious = tmp_path / "precious"
    precious.mkdir()
    (precious / "thesis.tex").write_text("...")
    with pytest.raises(ObjnerfError, match="out_dir.*refusing to replace"):
        write_tiny_dataset(precious)
    assert (precious / "thesis.tex").exists()


def test_writer_uncreatable_out_dir(tmp_path: Path):
    # root ignores permission bits, so make the parent a file: nothing can create a folder there
    (tmp_path / "a_file").write_text("")
    with pytest.raises(ObjnerfError, match="out_dir: .* cannot be created"):
        write_tiny_dataset(tmp_path / "a_file" / "out")


# --------------------------------------------------------------------------- nerfstudio layout


def nerfstudio_style_read(root: Path) -> dict:
    """What nerfstudio's ``nerfstudio-data`` parser takes from transforms.json, re-implemented:
    shared intrinsics and distortion at the top level, per-frame ``file_path`` /
    ``depth_file_path`` relative to the folder, ``transform_matrix`` as a 4x4 OpenGL
    camera-to-world (camera looks down -Z), ``depth_unit_scale_factor``."""
    meta = json.loads((root / "transforms.json").read_text())
    assert meta["camera_model"] in ("OPENCV", "PINHOLE")
    intrinsics = {key: float(meta[key]) for key in ("fl_x", "fl_y", "cx", "cy")}
    size = (int(meta["h"]), int(meta["w"]))
    distortion = [float(meta.get(key, 0.0)) for key in ("k1", "k2", "k3", "k4", "p1", "p2")]
    images, depths, poses = [], [], []
    for frame in meta["frames"]:
        images.append((root / frame["file_path"]).resolve(strict=True))
        depths.append((root / frame["depth_file_path"]).resolve(strict=True))
        poses.append(np.array(frame["transform_matrix"], dtype=np.float32))
        assert "mask_path" not in frame, "mask_path would be read by nerfstudio as a keep/ignore mask"
    return {"intrinsics": intrinsics, "size": size, "distortion": distortion, "images": images,
            "depths": depths, "poses": np.stack(poses), "depth_scale": float(meta["depth_unit_scale_factor"])}


def test_nerfstudio_layout(tiny_dataset: Path):
    parsed = nerfstudio_style_read(tiny_dataset)
    assert parsed["size"] == (6, 8) and parsed["distortion"] == [0.0] * 6
    assert parsed["poses"].shape == (3, 4, 4) and parsed["depth_scale"] == 1.0
    # OpenGL convention: the cameras look at the origin, so their -Z axis points at it
    for pose in parsed["poses"]:
        to_target = -pose[:3, 3] / np.linalg.norm(pose[:3, 3])
        assert np.dot(-pose[:3, 2], to_target) > 0.999
        assert pose[2, 1] > 0, "+Y of the image leans towards world up"
