"""Meshes written by other tools: every format trimesh reads, checked when a dataset is loaded, and
a training that an evaluation input cannot take away."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from objnerf import io
from objnerf.cli import compose
from objnerf.dataset import load_dataset
from objnerf.errors import DatasetError, ObjnerfError
from objnerf.mesh import read_mesh, read_own_ply, read_with_trimesh, write_ply
from tests.analytic_scene import SceneSpec, true_mesh, write_analytic_scene
from tests.conftest import run_stage

SMALL = SceneSpec(n_train=6, n_test=2, width=64, height=48, objects=("sphere",))
TINY_TRAIN = ("train.steps=20", "train.rays_per_step=512", "eval.mesh.resolution=48", "eval.previews=0")


@pytest.fixture(autouse=True)
def torch_threads_kept():
    """A stage run in this process sets torch's thread count for the whole process: put it back,
    or a later test's checkpoint fingerprint (which records the threads) would differ."""
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


def unit_cube_quads() -> tuple[np.ndarray, np.ndarray]:
    vertices = np.array([[x, y, z] for x in (0.0, 1.0) for y in (0.0, 1.0) for z in (0.0, 1.0)])
    quads = np.array([[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]])
    return vertices, quads


def ply_text(vertices, faces, extra_vertex_properties: bool = False) -> str:
    extra = "property float nx\nproperty float ny\nproperty float nz\nproperty uchar red\n" if extra_vertex_properties else ""
    lines = ["ply", "format ascii 1.0", "comment written by hand, as MeshLab would",
             f"element vertex {len(vertices)}", "property float x", "property float y", "property float z" + ("\n" + extra.rstrip() if extra else ""),
             f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    for v in vertices:
        lines.append(" ".join(f"{c:.9g}" for c in v) + (" 0 0 1 200" if extra_vertex_properties else ""))
    for f in faces:
        lines.append(" ".join(str(i) for i in [len(f), *f]))
    return "\n".join(lines) + "\n"


def big_endian_ply(vertices, faces) -> bytes:
    header = ("ply\nformat binary_big_endian 1.0\n"
              f"element vertex {len(vertices)}\nproperty double x\nproperty double y\nproperty double z\n"
              f"element face {len(faces)}\nproperty list uchar uint vertex_indices\nend_header\n").encode()
    records = np.empty(len(faces), dtype=[("n", "u1"), ("idx", ">u4", (3,))])
    records["n"], records["idx"] = 3, faces
    return header + np.ascontiguousarray(vertices, dtype=">f8").tobytes() + records.tobytes()


def area(vertices, faces) -> float:
    tri = vertices[faces]
    return float(0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum())


@pytest.fixture
def ball():
    return true_mesh("sphere")


@pytest.mark.parametrize("kind", ["ascii_ply", "big_endian_ply", "ply_with_normals_and_colours", "obj", "stl"])
def test_a_mesh_in_any_format_reads_as_the_same_surface(kind, ball, tmp_path):
    suffix = {"obj": ".obj", "stl": ".stl"}.get(kind, ".ply")
    path = tmp_path / f"ball{suffix}"
    if kind == "ascii_ply":
        path.write_text(ply_text(ball.vertices, ball.faces))
    elif kind == "ply_with_normals_and_colours":
        path.write_text(ply_text(ball.vertices, ball.faces, extra_vertex_properties=True))
    elif kind == "big_endian_ply":
        path.write_bytes(big_endian_ply(ball.vertices, ball.faces))
    else:
        trimesh.Trimesh(ball.vertices, ball.faces, process=False).export(path)
    mesh = read_mesh(path)
    assert len(mesh.faces) == len(ball.faces)
    assert area(mesh.vertices, mesh.faces) == pytest.approx(area(ball.vertices, ball.faces), rel=1e-6)
    np.testing.assert_allclose(mesh.bounds(), ball.bounds(), atol=1e-6)


def test_quads_become_two_triangles_each(tmp_path):
    vertices, quads = unit_cube_quads()
    for name, text in (("cube.ply", ply_text(vertices, quads)),
                       ("cube.obj", "".join(f"v {x} {y} {z}\n" for x, y, z in vertices) + "".join(f"f {' '.join(str(i + 1) for i in q)}\n" for q in quads))):
        (tmp_path / name).write_text(text)
        mesh = read_mesh(tmp_path / name)
        assert len(mesh.faces) == 12, name
        assert area(mesh.vertices, mesh.faces) == pytest.approx(6.0), name


def test_unreadable_meshes_are_one_line_errors(tmp_path):
    (tmp_path / "junk.ply").write_text("ply\nthis is not a header\n")
    (tmp_path / "points.ply").write_text("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
                                         "property float z\nend_header\n0 0 0\n")
    for name in ("junk.ply", "points.ply"):
        with pytest.raises(ObjnerfError) as caught:
            read_mesh(tmp_path / name)
        assert "\n" not in str(caught.value) and name in str(caught.value)


def test_the_projects_own_ply_reads_directly_as_trimesh_reads_it(ball, tmp_path):
    rng = np.random.default_rng(0)
    for name, mesh in (("ball", ball), ("random", type(ball)(rng.normal(size=(50, 3)), rng.integers(0, 50, size=(80, 3))))):
        path = tmp_path / f"{name}.ply"
        write_ply(path, mesh)
        direct, reference = read_own_ply(path), read_with_trimesh(path)
        assert direct is not None, name
        for got, want in ((direct.vertices, reference.vertices), (direct.faces, reference.faces)):
            assert got.dtype == want.dtype and np.array_equal(got, want), name
        assert np.array_equal(read_mesh(path).faces, reference.faces)


def test_only_the_own_layout_is_read_directly(ball, tmp_path):
    write_ply(tmp_path / "own.ply", ball)
    own = (tmp_path / "own.ply").read_bytes()
    (tmp_path / "truncated.ply").write_bytes(own[:-5])
    (tmp_path / "ascii.ply").write_text(ply_text(ball.vertices, ball.faces))
    (tmp_path / "big_endian.ply").write_bytes(big_endian_ply(ball.vertices, ball.faces))
    for name in ("truncated.ply", "ascii.ply", "big_endian.ply"):
        assert read_own_ply(tmp_path / name) is None, name
    with pytest.raises(ObjnerfError):
        read_mesh(tmp_path / "truncated.ply")


def test_a_face_beyond_the_vertices_is_a_one_line_error(ball, tmp_path):
    faces = ball.faces.copy()
    faces[3, 1] = len(ball.vertices)
    write_ply(tmp_path / "bad.ply", type(ball)(ball.vertices, faces))
    with pytest.raises(ObjnerfError, match="vertex indices") as caught:
        read_mesh(tmp_path / "bad.ply")
    assert "\n" not in str(caught.value)


def test_a_training_job_does_not_import_trimesh(scene, tmp_path):
    """trimesh's import (scipy.optimize, networkx) was 0.2 to 0.5 s of every training job."""
    code = ("import sys\nfrom objnerf.cli import compose\nfrom objnerf.train.stage import train_and_evaluate\n"
            f"cfg = compose('train', ['data={scene}', 'object=sphere', 'out_dir={tmp_path / 'run'}', "
            + ", ".join(f"'{o}'" for o in TINY_TRAIN) + "])\n"
            "train_and_evaluate(cfg)\nprint('trimesh' in sys.modules)\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    assert (tmp_path / "run" / "metrics.json").exists()
    assert done.stdout.strip().splitlines()[-1] == "False"


@pytest.fixture
def scene(tmp_path) -> Path:
    return write_analytic_scene(tmp_path / "scene", SMALL)


def test_a_dataset_with_an_unreadable_mesh_is_refused_when_loaded(scene):
    (scene / "meshes" / "sphere.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\nend_header\n")
    with pytest.raises(DatasetError) as caught:
        load_dataset(scene)
    assert "sphere.ply" in str(caught.value) and "\n" not in str(caught.value)
    result = run_stage("objnerf.train", f"data={scene}", "object=sphere", f"out_dir={scene.parent / 'run'}", *TINY_TRAIN)
    assert result.returncode != 0 and "sphere.ply" in result.stderr and "train sphere" not in result.stderr


@pytest.mark.slow
def test_a_dataset_with_ascii_ply_meshes_trains_and_scores_its_surface(scene):
    ball = read_mesh(scene / "meshes" / "sphere.ply")
    (scene / "meshes" / "sphere.ply").write_text(ply_text(ball.vertices, ball.faces))
    out = scene.parent / "run"
    result = run_stage("objnerf.train", f"data={scene}", "object=sphere", f"out_dir={out}", *TINY_TRAIN, "train.steps=100")
    assert result.returncode == 0, result.stderr[-2000:]
    metrics = io.read_json(out / "metrics.json")
    assert metrics["mesh_faces"] > 0 and metrics["not_computed"] == {}
    assert metrics["accuracy_cm"] < 2.0 and metrics["completeness_cm"] < 2.0, metrics


def test_an_evaluation_input_that_fails_late_loses_nothing(scene, tmp_path):
    """The true mesh turns unreadable after the dataset was loaded: the run still writes every
    image metric and names the surface metrics as not computed."""
    from objnerf.train.engine.trainer import Trainer, prepare
    from objnerf.train.stage import write_run

    cfg = compose("train", [f"data={scene}", "object=sphere", f"out_dir={tmp_path / 'run'}", *TINY_TRAIN])
    setup = prepare(cfg)
    trainer = Trainer(cfg, setup, torch.device("cpu"))
    for _ in range(cfg.train.steps):
        trainer.train_step()
    (scene / "meshes" / "sphere.ply").write_text("not a mesh any more\n")
    write_run(cfg, trainer, tmp_path / "run")
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert 0 <= metrics["iou"] <= 1 and "accuracy_cm" not in metrics
    assert list(metrics["not_computed"]) == ["surface_metrics"] and "sphere.ply" in metrics["not_computed"]["surface_metrics"]


@pytest.mark.slow
def test_a_crash_in_evaluation_keeps_the_trained_field_for_the_rerun(scene, tmp_path, monkeypatch):
    """Any other failure after training: the checkpoint is written, and the rerun resumes at the
    last step instead of training again."""
    import objnerf.train.stage as stage

    cfg = compose("train", [f"data={scene}", "object=sphere", f"out_dir={tmp_path / 'run'}", *TINY_TRAIN])

    def crash(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(stage, "evaluate_surface", crash)
    with pytest.raises(RuntimeError):
        stage.train_and_evaluate(cfg)
    checkpoint = tmp_path / ".run.checkpoint.pt"
    assert checkpoint.exists() and not (tmp_path / "run").exists()
    assert torch.load(checkpoint, weights_only=False)["step"] == 20
    monkeypatch.undo()
    stage.train_and_evaluate(cfg)
    assert (tmp_path / "run" / "metrics.json").exists() and not checkpoint.exists()
    assert io.read_json(tmp_path / "run" / "metrics.json")["steps"] == 20
