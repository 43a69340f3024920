"""The only module that talks to Blender: build the scene in bpy and render one view.

Cycles on the CPU (EEVEE and Workbench fall back to software EGL here and are ~20x slower). Each
view is rendered to one multi-layer EXR whose parts are Combined (linear RGB), Depth (z-depth in
metres) and Object Index (each object's ``pass_index``: its instance id, 0 for the room).

The pixel filter is shrunk to a point so that every sample goes through the pixel centre: colour,
depth and instance id then describe the same ray, the one docs/interface.md's pinhole model casts
(pixel centres at +0.5). The price is aliased edges in the RGB, which SIFT does not mind.

Amodal truth (one object as if the others were absent) is a second, cheap render of the same
view: the other objects are hidden from camera rays (the room and table stay), and only the
Depth and Object Index passes are read, so one sample, no bounces and a flat emission material
in place of every texture do (an emission-only surface has no BSDF, so Cycles samples no light).
The pixel filter is the scene's, so the amodal rays are the main render's rays.
"""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from objnerf.dataset import Intrinsics
from objnerf.mesh import TriMesh

NO_SURFACE_DEPTH = 1e5  # Cycles writes ~1e10 where a ray escapes; anything beyond this is "no surface"

# Cycles settings of a render whose colour is thrown away (see the module docstring).
ID_ONLY_CYCLES = {"samples": 1, "max_bounces": 0, "diffuse_bounces": 0, "use_fast_gi": False}


@dataclass
class Surface:
    """A mesh to render, what instance id it carries, and how it is textured."""

    mesh: TriMesh
    pass_index: int  # instance id; 0 for the room
    texture: np.ndarray  # H x W x 3 sRGB in [0, 1]
    tile_metres: float  # the texture repeats every this many metres
    camera_only: bool = False  # seen by the camera but cast no shadow and bounce no light


@contextlib.contextmanager
def quiet_stdout():
    """Silence Blender's C-level progress lines on stdout (our progress bar is on stderr)."""
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


class BlenderScene:
    """A Cycles scene holding ``surfaces``, a camera with ``intrinsics``, a sun and a sky."""

    def __init__(self, surfaces: dict[str, Surface], intrinsics: Intrinsics, samples: int, threads: int):
        with quiet_stdout():
            import bpy

            self.bpy = bpy
            bpy.ops.wm.read_factory_settings(use_empty=True)
        self.intrinsics = intrinsics
        scene = bpy.context.scene
        self.scene = scene
        self._setup_render(samples, threads)
        self._setup_world()
        self._objects = {}  # bpy object by name
        for name, surface in surfaces.items():
            self._objects[name] = self._add_surface(name, surface)
        self._flat = self._flat_material()
        camera_data = bpy.data.cameras.new("camera")
        camera_data.sensor_fit = "HORIZONTAL"
        camera_data.sensor_width = 36.0
        camera_data.lens = intrinsics.fl_x * 36.0 / intrinsics.w
        camera_data.clip_start = 0.01
        camera_data.clip_end = 100.0
        self.camera = bpy.data.objects.new("camera", camera_data)
        scene.collection.objects.link(self.camera)
        scene.camera = self.camera
        self._workdir = tempfile.TemporaryDirectory(prefix="objnerf-render-")

    def _setup_render(self, samples: int, threads: int) -> None:
        scene = self.scene
        render = scene.render
        render.engine = "CYCLES"
        scene.cycles.device = "CPU"
        scene.cycles.samples = samples
        scene.cycles.use_adaptive_sampling = False
        scene.cycles.use_denoising = False  # the denoiser smears the texture SIFT needs
        scene.cycles.filter_width = 0.01  # see the module docstring
        # Speed (measured on a 640x480 diorama frame, 2 cores): Principled -> Diffuse BSDF and
        # camera-only walls and floor took 4.6 s to 2.8 s, fast GI in place of a second diffuse
        # bounce to 2.4 s. The images stay shaded, with soft ambient light in every shadow.
        scene.cycles.max_bounces = 2
        scene.cycles.diffuse_bounces = 1
        scene.cycles.glossy_bounces = 0
        scene.cycles.transmission_bounces = 0
        scene.cycles.transparent_max_bounces = 0
        scene.cycles.caustics_reflective = False
        scene.cycles.caustics_refractive = False
        scene.cycles.use_light_tree = False
        scene.cycles.use_fast_gi = True
        scene.cycles.fast_gi_method = "REPLACE"
        render.resolution_x = self.intrinsics.w
        render.resolution_y = self.intrinsics.h
        render.resolution_percentage = 100
        render.use_persistent_data = True  # keep the BVH between views
        if threads > 0:
            render.threads_mode = "FIXED"
            render.threads = threads
        view_layer = scene.view_layers[0]
        view_layer.use_pass_z = True
        view_layer.use_pass_object_index = True
        settings = render.image_settings
        settings.media_type = "MULTI_LAYER_IMAGE"  # bpy 5.0: set before file_format
        settings.file_format = "OPEN_EXR_MULTILAYER"
        settings.color_depth = "32"
        settings.exr_codec = "ZIP"
        scene.view_settings.view_transform = "Standard"

    def _setup_world(self) -> None:
        bpy = self.bpy
        world = bpy.data.worlds.new("sky")
        world.use_nodes = True
        background = world.node_tree.nodes["Background"]
        background.inputs["Color"].default_value = (0.75, 0.80, 0.90, 1.0)
        background.inputs["Strength"].default_value = 1.2
        world.light_settings.distance = 0.3  # fast GI's ambient-occlusion reach, metres
        self.scene.world = world
        sun_data = bpy.data.lights.new("sun", type="SUN")
        sun_data.energy = 3.0
        sun_data.angle = np.deg2rad(8.0)  # soft shadow edges
        sun = bpy.data.objects.new("sun", sun_data)
        sun.rotation_euler = (np.deg2rad(35.0), np.deg2rad(10.0), np.deg2rad(-30.0))
        self.scene.collection.objects.link(sun)

    def _add_surface(self, name: str, surface: Surface):
        bpy = self.bpy
        mesh = bpy.data.meshes.new(name)
        mesh.from_pydata(surface.mesh.vertices.tolist(), [], surface.mesh.faces.tolist())
        mesh.update()
        obj = bpy.data.objects.new(name, mesh)
        obj.pass_index = surface.pass_index
        if surface.camera_only:
            obj.visible_diffuse = obj.visible_glossy = obj.visible_shadow = obj.visible_transmission = False
        obj.data.materials.append(self._material(name, surface))
        self.scene.collection.objects.link(obj)
        return obj

    def _material(self, name: str, surface: Surface):
        bpy = self.bpy
        texture = surface.texture
        image = bpy.data.images.new(f"{name}-texture", texture.shape[1], texture.shape[0], alpha=False)
        rgba = np.concatenate([texture[::-1], np.ones(texture.shape[:2] + (1,), np.float32)], axis=2)
        image.pixels.foreach_set(rgba.ravel())
        image.pack()
        material = bpy.data.materials.new(name)
        material.use_nodes = True
        nodes, links = material.node_tree.nodes, material.node_tree.links
        nodes.remove(nodes["Principled BSDF"])
        shader = nodes.new("ShaderNodeBsdfDiffuse")
        links.new(shader.outputs["BSDF"], nodes["Material Output"].inputs["Surface"])
        coords = nodes.new("ShaderNodeTexCoord")
        mapping = nodes.new("ShaderNodeMapping")
        mapping.inputs["Scale"].default_value = (1 / surface.tile_metres,) * 3
        tex = nodes.new("ShaderNodeTexImage")
        tex.image = image
        tex.projection = "BOX"  # no UVs needed: the object-space position picks the texel
        tex.projection_blend = 0.15
        tex.interpolation = "Closest"  # crisp texels
        links.new(coords.outputs["Object"], mapping.inputs["Vector"])
        links.new(mapping.outputs["Vector"], tex.inputs["Vector"])
        links.new(tex.outputs["Color"], shader.inputs["Color"])
        return material

    def _flat_material(self):
        """An emission-only material: what the id-only renders put on every surface."""
        material = self.bpy.data.materials.new("flat")
        material.use_nodes = True
        nodes, links = material.node_tree.nodes, material.node_tree.links
        nodes.remove(nodes["Principled BSDF"])
        emission = nodes.new("ShaderNodeEmission")
        links.new(emission.outputs["Emission"], nodes["Material Output"].inputs["Surface"])
        return material

    def render(self, c2w: np.ndarray, sample_seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Render the view ``c2w`` (OpenGL camera-to-world, as Blender's) and return float32
        scene-linear RGB (H x W x 3, as Cycles computes it: see ``sensor.linear_to_srgb8`` for the
        8-bit image), float32 z-depth in metres (0: no surface) and uint16 instance ids.

        ``sample_seed`` must differ between views: with one seed, Cycles' sampling noise is the
        same pattern at the same pixels in every view, and SIFT matches that pattern across views
        as if the camera had not moved (seen here: structure-from-motion collapsed).
        """
        self.scene.cycles.seed = sample_seed
        channels = self._render_passes(c2w)
        linear = _channel(channels, "Combined")[..., :3].astype(np.float32)
        return linear, _z_depth(channels), _instance_ids(channels)

    def render_alone(self, c2w: np.ndarray, object_ids: list[int]) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        """Each object of ``object_ids`` alone in the view ``c2w``: its bool silhouette and its
        float32 z-depth (0 elsewhere, and where no surface, as in :meth:`render`), the other
        objects hidden from camera rays and the room kept. The scene's full settings and every
        object's visibility are restored afterwards, also after an error."""
        truths = {}
        with self._id_only_settings():
            for object_id in object_ids:
                with self._hide_other_objects(object_id):
                    channels = self._render_passes(c2w)
                mask = _instance_ids(channels) == object_id
                truths[object_id] = (mask, np.where(mask, _z_depth(channels), np.float32(0.0)))
        return truths

    @contextlib.contextmanager
    def _id_only_settings(self):
        """ID_ONLY_CYCLES and the flat material while inside, the full settings after."""
        cycles, layer = self.scene.cycles, self.scene.view_layers[0]
        saved = {name: getattr(cycles, name) for name in ID_ONLY_CYCLES}
        saved_override = layer.material_override
        try:
            for name, value in ID_ONLY_CYCLES.items():
                setattr(cycles, name, value)
            layer.material_override = self._flat
            yield
        finally:
            for name, value in saved.items():
                setattr(cycles, name, value)
            layer.material_override = saved_override

    @contextlib.contextmanager
    def _hide_other_objects(self, object_id: int):
        """Camera rays pass through every object but ``object_id`` (the room, id 0, stays)."""
        others = [obj for obj in self._objects.values() if obj.pass_index not in (0, object_id)]
        try:
            for obj in others:
                obj.visible_camera = False
            yield
        finally:
            for obj in others:
                obj.visible_camera = True

    def _render_passes(self, c2w: np.ndarray) -> dict[str, np.ndarray]:
        """Render the view ``c2w`` with the current settings: every EXR channel by name."""
        import OpenEXR

        self.camera.matrix_world = _to_blender_matrix(c2w)
        path = Path(self._workdir.name) / "view.exr"
        self.scene.render.filepath = str(path)
        with quiet_stdout():
            self.bpy.ops.render.render(write_still=True)
        channels: dict[str, np.ndarray] = {}
        with OpenEXR.File(str(path)) as exr:
            for part in exr.parts:
                for channel_name, channel in part.channels.items():
                    channels[channel_name] = np.array(channel.pixels)
        return channels

    def close(self) -> None:
        self._workdir.cleanup()


def _channel(channels: dict[str, np.ndarray], suffix: str) -> np.ndarray:
    for name, pixels in channels.items():
        if name.endswith(suffix):
            return pixels
    raise RuntimeError(f"the rendered EXR has no {suffix} channel (has {sorted(channels)})")


def _z_depth(channels: dict[str, np.ndarray]) -> np.ndarray:
    """The Depth pass as float32 metres, 0 where the ray met no surface."""
    depth = _channel(channels, "Depth.Z").astype(np.float32)
    depth[~np.isfinite(depth) | (depth > NO_SURFACE_DEPTH)] = 0.0
    return depth


def _instance_ids(channels: dict[str, np.ndarray]) -> np.ndarray:
    return np.rint(_channel(channels, "Object Index.X")).astype(np.uint16)


def _to_blender_matrix(c2w: np.ndarray):
    from mathutils import Matrix

    return Matrix(np.asarray(c2w, dtype=np.float64).tolist())
