"""Eight-view metallic renders of meshes, for image metrics (FID / KID), rendered by Blender (bpy).

MeshGPT (section 4.1) scores generated shapes by FID and KID over images: "we render both the
generated meshes and the ShapeNet meshes as images from eight different viewpoints using
Blender, applying a metallic material to emphasize the geometric structures". This module renders
such views, one scene built once and reused for every mesh of a run.

Normalisation
-------------
Every mesh is normalised before rendering, whatever its source: the bounding box of the vertices
that faces use is centred at the origin and its longest side scaled to 1 (uniform scale, no
rotation), as :func:`meshgpt_data.mesh.geometry.to_canonical_frame` does for z-up input. Generated
meshes (dequantized tokens, slightly inside the unit box) and reference meshes therefore fill the
frame alike. Input is expected in the canonical frame's orientation: z up (see
:func:`mesh_items_from_folder` for y-up files).

Views
-----
:data:`VIEW_COUNT` perspective views at azimuths 0, 45, ..., 315 degrees around the vertical (z)
axis and a fixed elevation :data:`VIEW_ELEVATION`, each looking at the origin from
:data:`CAMERA_DISTANCE` with a square field of view of :data:`CAMERA_FOV` degrees. Azimuth 0 is
the front (the camera on the -y side looking towards +y); azimuth grows towards +x
(counter-clockwise seen from above). The distance frames the whole box ``[-0.5, 0.5]^3`` from any
azimuth with at least :data:`FRAME_MARGIN` of slack per side (its corners project within
``1 / FRAME_MARGIN`` of the half-width), so no normalised mesh is ever cut.

The lighting moves with the camera: implemented as one fixed camera and light rig, with the mesh
turned by ``-azimuth`` about z for each view, which gives exactly the image of a camera at that
azimuth whose studio lighting turns with it. Every view is therefore lit the same way relative to
the viewer (and a box shows the same light/dark pattern in every view).

Material and lighting (Cycles, the default)
-------------------------------------------
A light grey metal, Principled BSDF with Metallic 1, roughness :data:`METAL_ROUGHNESS`, base
colour :data:`METAL_COLOR`, flat shaded (one normal per triangle, so facets show). A metal shows
only what it reflects; under a uniform world every face would look alike, so the world is a
studio gradient that varies with direction (:data:`WORLD_RAMP`, :data:`WORLD_KEY`): bright above
the horizon, dark below, brighter on the camera's left (the key) than on its right (the fill).
From 30 degrees above, upward faces reflect the sky and vertical faces the floor, and faces
turned left or right of the viewer reflect the key or the fill side, so differently oriented
faces get clearly different shades (a box's three visible sides differ by 30+ grey levels). A
soft sun from the upper left (:data:`SUN_STRENGTH`) adds highlights where a face's normal halves
the sun and view directions.

Cycles runs on the CPU with a fixed seed and a fixed sample count (:data:`DEFAULT_SAMPLES`), no
adaptive sampling and no denoiser: OpenImageDenoise gave identical bytes twice and across thread
counts on one machine, but a neural network run with CPU-specific kernels is not something to
rely on for byte-identical output on other CPUs, it cost about 0.3 s per view and barely lowered
the error at these sizes. Scene data persists between renders (``use_persistent_data``), so the
views after the first only move a transform: about 3x faster. The camera sees no background:
film is transparent and the image is composed over white by Pillow.

Measured on 2 CPU cores (a chair of 4,200 triangles, 256 px): about 0.8 s per view at the
default 64 samples (6.4 s per mesh), 0.6 s at 48 and 0.4 s at 32; render time grows linearly
with samples. The grain left on the mesh, RMS against a 512-sample render, is about 3.6 grey
levels at 64 samples, 4.5 at 48 and 5.3 at 32 (visible on flat faces that reflect other parts).

``engine="workbench"`` is a fast approximation: Blender's workbench engine with MATCAP lighting
(the bundled :data:`WORKBENCH_MATCAP` matcap, converted to grey) on the same flat-shaded mesh,
about 0.06 s per view at 256 px. A matcap lights by the view-space normal, so it is
view-relative too; it has no self-reflections and no sun. It needs an OpenGL context (headless EGL;
see :mod:`meshgpt_data.blender.grid`); where none can be made Blender aborts the process, so its first
use in a process is probed in a subprocess and raises a ``RuntimeError`` if the probe fails.
Workbench images are not interchangeable with Cycles ones: score a generated set and its
reference set with the same engine and settings (the manifest records them).

Determinism
-----------
The same mesh and settings give identical pixels, and identical PNG bytes (encoded by Pillow,
no timestamps): Cycles' sampling pattern depends only on the seed, the pixel and the sample index
(1 and 2 render threads give identical bytes), and a mesh renders the same whatever the scene
rendered before it. Blender prints onto file descriptor 1 from C; rendering
points fd 1 at stderr, so stdout stays clean.

Process hygiene
---------------
bpy is the first heavy import of this module: it must precede pymeshlab in a process (the two
ship different libembree4 builds). bpy keeps one global state per process and is not thread-safe:
render from one thread. A :class:`ViewRenderer` removes everything it created when closed.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path, PurePosixPath
from types import TracebackType
from typing import Any, Self

import bpy  # bpy first: see the module docstring
import numpy as np
from mathutils import Vector
from PIL import Image

from ..console.progress import task_progress
from ..mesh.geometry import (
    GeometryError,
    remove_unreferenced_vertices,
    to_canonical_frame,
    validate,
)
from .grid import (
    CYCLES,
    WORKBENCH,
    _probe_workbench,
    _render_quietly,
    _stdout_to_stderr,
    configure_output,
    deterministic_cycles,
    render_engine,
)

__all__ = [
    "CAMERA_DISTANCE",
    "CAMERA_FOV",
    "DEFAULT_SAMPLES",
    "DEFAULT_SIZE",
    "VIEW_AZIMUTHS",
    "VIEW_COUNT",
    "VIEW_ELEVATION",
    "MeshItem",
    "ViewRenderer",
    "camera_location",
    "contact_sheet",
    "mesh_items_from_dataset",
    "mesh_items_from_folder",
    "normalise_mesh",
    "render_folder",
    "render_views",
    "view_cameras",
    "workbench_available",
]

# --------------------------------------------------------------------------- constants

#: Views per mesh.
VIEW_COUNT = 8
#: Camera azimuths in degrees, around z from the front (-y) towards +x.
VIEW_AZIMUTHS: tuple[float, ...] = tuple(360.0 * i / VIEW_COUNT for i in range(VIEW_COUNT))
#: Camera elevation above the xy plane in degrees, the same for every view.
VIEW_ELEVATION = 30.0
#: Distance from the origin to the camera (normalised units: the mesh's longest side is 1).
CAMERA_DISTANCE = 2.65
#: Field of view in degrees (horizontal = vertical: the images are square).
CAMERA_FOV = 40.0
#: The box [-0.5, 0.5]^3 fits from every azimuth with at least this factor of slack per side.
FRAME_MARGIN = 1.05
#: Near and far clipping distances: the box lies within CAMERA_DISTANCE +- sqrt(3) / 2.
CAMERA_CLIP = (0.5, 6.0)

#: Image side in pixels.
DEFAULT_SIZE = 256
#: Cycles samples per pixel (path tracing; no denoiser, no adaptive sampling).
DEFAULT_SAMPLES = 64
#: Cycles noise seed.
CYCLES_SEED = 0

#: Linear RGB base colour of the metal (light grey) and its roughness.
METAL_COLOR = (0.8, 0.8, 0.8)
METAL_ROUGHNESS = 0.35
#: World radiance against the z of the direction (-1 straight down .. 1 straight up), linear
#: grey: a dark floor, a soft horizon and a bright zenith.
WORLD_RAMP: tuple[tuple[float, float], ...] = ((-1.0, 0.03), (-0.3, 0.15), (0.05, 0.35), (1.0, 0.7))
#: The world is scaled by ``1 + WORLD_KEY * (-x)`` (x of the direction, camera right = +x at the
#: rig's azimuth 0): the camera's left side is the key, its right side the fill.
WORLD_KEY = 0.85
#: A soft sun for highlights: strength (W/m^2; 0: none), angular diameter in degrees, and the
#: direction it shines from in the rig's frame (camera at azimuth 0: -y front, +x right, z up).
SUN_STRENGTH = 2.0
SUN_ANGLE = 15.0
SUN_FROM = (-0.6, -0.8, 1.0)

#: Workbench approximation: a metal matcap bundled with Blender and the single surface colour it is
#: multiplied by (below 1 so that highlights stay off the white background). The matcap is tinted
#: (bluish above, warm below); images are converted to grey like the Cycles ones.
WORKBENCH_MATCAP = "metal_shiny.exr"
WORKBENCH_COLOR = (0.85, 0.85, 0.85)

#: sRGB 8-bit background of the composed image.
BACKGROUND_RGB = (255, 255, 255)

#: Files of :func:`render_folder`.
MANIFEST_NAME = "render_manifest.json"
FAILURES_NAME = "render_failures.jsonl"
NORMALISATION = "bounding box of the referenced vertices centred at the origin, longest side 1"

#: A mesh to render: ``(name, vertices (V, 3) float, faces (F, 3) int)``, or
#: ``(name, load)`` where ``load()`` returns ``(vertices, faces)`` and may raise (a failure is
#: recorded). Loading lazily lets :func:`render_folder` skip finished meshes without reading them.
MeshItem = (
    tuple[str, np.ndarray, np.ndarray]
    | tuple[str, Callable[[], tuple[np.ndarray, np.ndarray]]]
)

_workbench_ok: bool | None = None


# --------------------------------------------------------------------------- cameras


def view_cameras() -> list[tuple[float, float]]:
    """The views as ``(azimuth, elevation)`` in degrees, in file order (``view_0`` first)."""
    return [(az, VIEW_ELEVATION) for az in VIEW_AZIMUTHS]


def camera_location(azimuth: float, elevation: float = VIEW_ELEVATION) -> np.ndarray:
    """World position ``(3,) float64`` of the camera of a view; it looks at the origin, z up."""
    az, el = math.radians(azimuth), math.radians(elevation)
    direction = np.array([math.cos(el) * math.sin(az), -math.cos(el) * math.cos(az), math.sin(el)])
    return CAMERA_DISTANCE * direction


def _camera_settings() -> dict[str, Any]:
    return {
        "views": [{"azimuth": az, "elevation": el} for az, el in view_cameras()],
        "distance": CAMERA_DISTANCE,
        "fov_degrees": CAMERA_FOV,
        "projection": "perspective",
        "look_at": [0.0, 0.0, 0.0],
        "up": "z",
    }


# --------------------------------------------------------------------------- normalisation


def normalise_mesh(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Check a mesh and move it into the render frame.

    Parameters
    ----------
    vertices : (V, 3) float
    faces : (F, 3) int, indices into ``vertices``.

    Returns
    -------
    vertices : (V', 3) float64
        The vertices that faces use, their bounding box centred at the origin and its longest
        side scaled to 1.
    faces : (F, 3) int64
        Re-indexed.

    Raises :class:`~meshgpt_data.mesh.geometry.GeometryError` for no faces, NaN/inf coordinates, an
    index out of range, a mesh of zero extent or zero surface area.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces)
    if vertices.ndim != 2 or faces.ndim != 2:
        raise GeometryError("invalid_geometry", "vertices must be (V, 3) and faces (F, 3)")
    if faces.size and not np.issubdtype(faces.dtype, np.integer):
        raise GeometryError("invalid_geometry", f"faces must be integers, not {faces.dtype}")
    faces = faces.astype(np.int64, copy=False)
    validate(vertices, faces)
    # unreferenced vertices (possibly far away, or NaN) must not set the bounding box
    vertices, faces = remove_unreferenced_vertices(vertices, faces)
    vertices = to_canonical_frame(vertices, "z")
    # collinear triangles survive Blender's validate() and render as nothing: 8 white images
    # would enter FID as if they were a mesh
    corners = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1).sum()
    if not area > 1e-12:
        raise GeometryError("invalid_geometry", "the mesh has zero surface area")
    return vertices, faces


# --------------------------------------------------------------------------- scene


def workbench_available() -> bool:
    """Whether the workbench engine can render here: a probe render in a subprocess, once per
    process (where no OpenGL context can be made, Blender aborts the process instead of
    raising, so it is never tried in this one first)."""
    global _workbench_ok
    if _workbench_ok is None:
        _workbench_ok = _probe_workbench()
    return _workbench_ok


def _engine_id(engine: str) -> str:
    """``CYCLES`` or ``BLENDER_WORKBENCH``; workbench only where :func:`workbench_available`."""
    engine_id = render_engine(engine)
    if engine_id == WORKBENCH and not workbench_available():
        raise RuntimeError(
            "the workbench engine cannot render here (no OpenGL/EGL context): use engine='cycles'"
        )
    return engine_id


class ViewRenderer:
    """A private bpy scene (camera, metal, world) that renders the eight views of meshes.

    Build once, render many meshes, then :meth:`close` (or use it as a context manager): the
    scene and every datablock it created are removed.

    Parameters
    ----------
    size : side of the square images in pixels.
    engine : ``"cycles"`` (default), ``"workbench"`` or ``"auto"`` (see
        :func:`meshgpt_data.blender.grid.render_engine`).
    samples : Cycles samples per pixel (ignored by workbench).
    """

    def __init__(
        self, size: int = DEFAULT_SIZE, engine: str = "cycles", samples: int = DEFAULT_SAMPLES
    ):
        size, samples = int(size), int(samples)
        if size < 8:
            raise ValueError("size must be at least 8 pixels")
        if samples < 1:
            raise ValueError("samples must be at least 1")
        self.engine = _engine_id(engine)
        self.size = size
        self.samples = samples
        self._created: list[tuple[Any, Any]] = []  # (bpy.data collection, datablock), in order
        self._tmp = tempfile.TemporaryDirectory(prefix="meshgpt_views_")
        self.scene = bpy.data.scenes.new("meshgpt_views")
        try:
            self._setup()
        except BaseException:
            self.close()
            raise

    # -- construction ---------------------------------------------------------------------
    def _keep(self, collection, block):
        self._created.append((collection, block))
        return block

    def _setup(self) -> None:
        configure_output(self.scene, self.engine, self.size)
        # keep Cycles' scene data between renders: between views only a transform moves (3x faster)
        self.scene.render.use_persistent_data = True

        cam_data = self._keep(bpy.data.cameras, bpy.data.cameras.new("meshgpt_views_camera"))
        cam_data.type = "PERSP"
        cam_data.sensor_fit = "HORIZONTAL"
        cam_data.angle = math.radians(CAMERA_FOV)
        cam_data.clip_start, cam_data.clip_end = CAMERA_CLIP
        camera = bpy.data.objects.new("meshgpt_views_camera", cam_data)
        self._keep(bpy.data.objects, camera)
        # the rig's camera sits at azimuth 0; the mesh turns instead (see the module docstring)
        location = camera_location(0.0)
        camera.location = Vector(location)
        camera.rotation_mode = "QUATERNION"
        camera.rotation_quaternion = Vector(-location).to_track_quat("-Z", "Y")
        self.scene.collection.objects.link(camera)
        self.scene.camera = camera

        material = self._keep(bpy.data.materials, bpy.data.materials.new("meshgpt_views_metal"))
        self.material = material
        if self.engine == WORKBENCH:
            self._setup_workbench()
        else:
            self._setup_cycles(material)

    def _setup_workbench(self) -> None:
        display = self.scene.display
        display.render_aa = "8"
        shading = display.shading
        shading.light = "MATCAP"
        shading.studio_light = WORKBENCH_MATCAP
        shading.color_type = "SINGLE"
        shading.single_color = WORKBENCH_COLOR
        shading.show_cavity = False
        shading.show_shadows = False
        shading.show_specular_highlight = False
        shading.show_backface_culling = False
        shading.show_xray = False
        shading.show_object_outline = False

    def _setup_cycles(self, material) -> None:
        # a metal needs glossy bounces only: one to see the world, more for self-reflection; the
        # indirect clamp keeps rare bright self-reflection paths from leaving fireflies
        deterministic_cycles(self.scene, self.samples, CYCLES_SEED, max_bounces=4, glossy_bounces=3, diffuse_bounces=0,
                             transmission_bounces=0, volume_bounces=0, transparent_max_bounces=0,
                             sample_clamp_indirect=4.0)

        material.use_nodes = True
        bsdf = material.node_tree.nodes["Principled BSDF"]
        bsdf.inputs["Base Color"].default_value = (*METAL_COLOR, 1.0)
        bsdf.inputs["Metallic"].default_value = 1.0
        bsdf.inputs["Roughness"].default_value = METAL_ROUGHNESS

        world = self._keep(bpy.data.worlds, bpy.data.worlds.new("meshgpt_views_world"))
        world.use_nodes = True
        nodes, links = world.node_tree.nodes, world.node_tree.links
        background = nodes["Background"]
        # direction of the world ray (Generated = the normalised ray direction for a world)
        coords = nodes.new("ShaderNodeTexCoord")
        xyz = nodes.new("ShaderNodeSeparateXYZ")
        links.new(coords.outputs["Generated"], xyz.inputs["Vector"])
        to_unit = nodes.new("ShaderNodeMapRange")  # z in [-1, 1] -> ramp position in [0, 1]
        to_unit.clamp = True
        to_unit.inputs["From Min"].default_value = -1.0
        to_unit.inputs["From Max"].default_value = 1.0
        links.new(xyz.outputs["Z"], to_unit.inputs["Value"])
        ramp = nodes.new("ShaderNodeValToRGB")
        ramp.color_ramp.interpolation = "EASE"
        stops = ramp.color_ramp.elements
        while len(stops) < len(WORLD_RAMP):
            stops.new(0.5)
        for stop, (z, value) in zip(stops, WORLD_RAMP):
            stop.position = (z + 1.0) / 2.0
            stop.color = (value, value, value, 1.0)
        links.new(to_unit.outputs["Result"], ramp.inputs["Fac"])
        key = nodes.new("ShaderNodeMapRange")  # x in [-1, 1] -> 1 + WORLD_KEY .. 1 - WORLD_KEY
        key.clamp = True
        key.inputs["From Min"].default_value = -1.0
        key.inputs["From Max"].default_value = 1.0
        key.inputs["To Min"].default_value = 1.0 + WORLD_KEY
        key.inputs["To Max"].default_value = 1.0 - WORLD_KEY
        links.new(xyz.outputs["X"], key.inputs["Value"])
        shade = nodes.new("ShaderNodeMix")
        shade.data_type = "RGBA"
        shade.blend_type = "MULTIPLY"
        shade.inputs["Factor"].default_value = 1.0
        links.new(ramp.outputs["Color"], shade.inputs["A"])
        links.new(key.outputs["Result"], shade.inputs["B"])
        links.new(shade.outputs["Result"], background.inputs["Color"])
        background.inputs["Strength"].default_value = 1.0
        self.scene.world = world

        if SUN_STRENGTH > 0:
            sun_data = self._keep(bpy.data.lights, bpy.data.lights.new("meshgpt_views_sun", "SUN"))
            sun_data.energy = SUN_STRENGTH
            sun_data.angle = math.radians(SUN_ANGLE)
            sun = self._keep(bpy.data.objects, bpy.data.objects.new("meshgpt_views_sun", sun_data))
            sun.rotation_mode = "QUATERNION"
            sun.rotation_quaternion = (-Vector(SUN_FROM)).to_track_quat("-Z", "Y")
            self.scene.collection.objects.link(sun)

    # -- rendering ------------------------------------------------------------------------
    def render(self, vertices: np.ndarray, faces: np.ndarray) -> list[np.ndarray]:
        """The eight views of one mesh.

        Parameters
        ----------
        vertices : (V, 3) float, z up; normalised here (see :func:`normalise_mesh`).
        faces : (F, 3) int, indices into ``vertices``.

        Returns
        -------
        list of :data:`VIEW_COUNT` arrays ``(size, size, 3) uint8``, sRGB on white, in the order
        of :func:`view_cameras`.

        Raises :class:`~meshgpt_data.mesh.geometry.GeometryError` for an unusable mesh.
        """
        if self.scene is None:
            raise RuntimeError("the renderer is closed")
        vertices, faces = normalise_mesh(vertices, faces)
        mesh = bpy.data.meshes.new("meshgpt_views_mesh")
        obj = None
        try:
            flat_v = np.ascontiguousarray(vertices, dtype=np.float32).ravel()
            flat_f = np.ascontiguousarray(faces, dtype=np.int32).ravel()
            mesh.vertices.add(len(vertices))
            mesh.vertices.foreach_set("co", flat_v)
            mesh.loops.add(flat_f.size)
            mesh.loops.foreach_set("vertex_index", flat_f)
            mesh.polygons.add(len(faces))
            mesh.polygons.foreach_set("loop_start", np.arange(0, flat_f.size, 3, dtype=np.int32))
            # flat shading (new faces are smooth since Blender 4.1): the facets must show
            mesh.polygons.foreach_set("use_smooth", np.zeros(len(faces), dtype=bool))
            with _stdout_to_stderr():
                mesh.update(calc_edges=True)
                # degenerate triangles (a repeated corner) are invalid in Blender: drop them
                mesh.validate(verbose=False)
            if len(mesh.polygons) == 0:
                raise GeometryError("invalid_geometry", "every face is degenerate")
            mesh.materials.append(self.material)
            obj = bpy.data.objects.new("meshgpt_views_mesh", mesh)
            obj.rotation_mode = "XYZ"
            self.scene.collection.objects.link(obj)
            target = os.path.join(self._tmp.name, "view.png")
            images = []
            for azimuth in VIEW_AZIMUTHS:
                # turning the mesh by -azimuth = moving the camera (and its lights) to +azimuth
                obj.rotation_euler = (0.0, 0.0, -math.radians(azimuth))
                self.scene.render.filepath = target
                with _render_quietly():
                    bpy.ops.render.render(write_still=True, scene=self.scene.name)
                images.append(_on_white(target, self.size))
            return images
        finally:
            if obj is not None:
                bpy.data.objects.remove(obj)
            bpy.data.meshes.remove(mesh)

    def settings(self) -> dict[str, Any]:
        """What determines the pixels: engine, size, samples, cameras, material, normalisation."""
        out: dict[str, Any] = {
            "engine": "cycles" if self.engine == CYCLES else "workbench",
            "size": self.size,
            "blender_version": bpy.app.version_string,
            "cameras": _camera_settings(),
            "normalisation": NORMALISATION,
            "background_rgb": list(BACKGROUND_RGB),
        }
        if self.engine == CYCLES:
            out.update(
                samples=self.samples,
                seed=CYCLES_SEED,
                denoising=False,
                adaptive_sampling=False,
                material={
                    "type": "principled_bsdf",
                    "metallic": 1.0,
                    "roughness": METAL_ROUGHNESS,
                    "base_color_linear": list(METAL_COLOR),
                    "shading": "flat",
                },
                world={"ramp_z": [list(p) for p in WORLD_RAMP], "key_minus_x": WORLD_KEY},
                sun={"strength": SUN_STRENGTH, "angle": SUN_ANGLE, "from": list(SUN_FROM)},
                lighting="turns with the camera",
            )
        else:
            out.update(
                material={
                    "type": "workbench_matcap",
                    "matcap": WORKBENCH_MATCAP,
                    "color": list(WORKBENCH_COLOR),
                    "shading": "flat",
                }
            )
        return out

    def close(self) -> None:
        """Remove the scene and everything it created (idempotent)."""
        if self.scene is not None:
            bpy.data.scenes.remove(self.scene)
            self.scene = None
        for collection, block in reversed(self._created):
            collection.remove(block)
        self._created.clear()
        self._tmp.cleanup()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def _on_white(path: str, size: int) -> np.ndarray:
    """The straight-alpha RGBA PNG Blender wrote, composed over white and made grey.

    Returns ``(size, size, 3) uint8`` with R = G = B. Cycles' grey metal under a grey world is
    already grey (the conversion, luma with weights summing to one, leaves it unchanged); the
    workbench matcap is tinted and becomes grey like it.
    """
    with Image.open(path) as rendered:
        rgba = rendered.convert("RGBA")
        rgba.load()
    image = Image.new("RGBA", (size, size), (*BACKGROUND_RGB, 255))
    image.alpha_composite(rgba)
    return np.asarray(image.convert("L").convert("RGB"))


def render_views(
    vertices: np.ndarray,
    faces: np.ndarray,
    size: int = DEFAULT_SIZE,
    engine: str = "cycles",
    samples: int = DEFAULT_SAMPLES,
) -> list[np.ndarray]:
    """Render the eight views of one mesh (a scene is built and removed; for many meshes use
    :class:`ViewRenderer` or :func:`render_folder`, which build it once).

    Parameters
    ----------
    vertices : (V, 3) float, z up; normalised before rendering (see the module docstring).
    faces : (F, 3) int
    size : side of each square image in pixels.
    engine : ``"cycles"`` (metal, path traced) or ``"workbench"`` (matcap approximation).
    samples : Cycles samples per pixel.

    Returns
    -------
    list of :data:`VIEW_COUNT` arrays ``(size, size, 3) uint8``, in the order of
    :func:`view_cameras`. Raises :class:`~meshgpt_data.mesh.geometry.GeometryError` for a bad mesh.
    """
    with ViewRenderer(size, engine, samples) as renderer:
        return renderer.render(vertices, faces)


# --------------------------------------------------------------------------- folders


def _check_name(name: str) -> str:
    """A relative POSIX path without ``..``; raises ValueError otherwise."""
    if not isinstance(name, str) or not name.strip():
        raise ValueError(f"bad mesh name {name!r}")
    path = PurePosixPath(name.replace("\\", "/"))
    if path.is_absolute() or any(part in ("..", ".") for part in path.parts) or not path.parts:
        raise ValueError(f"mesh name must be a relative path without '..': {name!r}")
    return str(path)


def _view_paths(folder: Path) -> list[Path]:
    return [folder / f"view_{i}.png" for i in range(VIEW_COUNT)]


def _write_atomic(path: Path, write: Callable[[Any], None]) -> None:
    """Write through a temporary file in the same folder, then rename (readers never see half)."""
    # a name of our own rather than mkstemp's: mkstemp makes files readable by their owner only
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            write(f)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def _write_png(path: Path, image: np.ndarray) -> None:
    _write_atomic(path, lambda f: Image.fromarray(image, "RGB").save(f, format="PNG"))


def _write_json(path: Path, data: Any) -> None:
    text = json.dumps(data, indent=2, sort_keys=True) + "\n"
    _write_atomic(path, lambda f: f.write(text.encode("utf-8")))


#: The render bar's counts of rendered, skipped (already there) and failed meshes.
RENDER_COUNTS = ("rendered [green]{task.fields[rendered]}[/] skipped {task.fields[skipped]} "
                 "failed [red]{task.fields[failed]}[/]")


def _load(item: Any) -> tuple[np.ndarray, np.ndarray]:
    """The ``(vertices, faces)`` of a :data:`MeshItem` (calling its loader if it has one)."""
    if len(item) == 2 and callable(item[1]):
        vertices, faces = item[1]()
        return vertices, faces
    if len(item) == 3:
        return item[1], item[2]
    raise TypeError("an item is (name, vertices, faces) or (name, load)")


def _try_render(
    renderer: ViewRenderer, item: Any
) -> tuple[list[np.ndarray] | None, tuple[str, str] | None]:
    """``(views, None)`` for an item, or ``(None, (reason, detail))`` if it cannot be rendered.

    Whatever a loader raises is the item's failure (a bad file, bad data). Rendering failures
    are the mesh's only when it is unusable (``GeometryError``, arrays that are not numbers);
    anything else (Blender, a full disk) is raised.
    """
    try:
        vertices, faces = _load(item)
    except Exception as e:  # noqa: BLE001  (recorded, not raised: see the docstring)
        reason = e.reason if isinstance(e, GeometryError) else "unreadable"
        return None, (reason, str(e) or type(e).__name__)
    try:
        return renderer.render(vertices, faces), None
    except GeometryError as e:
        return None, (e.reason, e.detail)
    except (ValueError, TypeError) as e:
        return None, ("invalid_geometry", f"{type(e).__name__}: {e}")


def render_folder(
    items: Iterable[MeshItem],
    out: str | os.PathLike,
    size: int = DEFAULT_SIZE,
    engine: str = "cycles",
    samples: int = DEFAULT_SAMPLES,
    progress: bool = True,
    overwrite: bool = False,
    total: int | None = None,
) -> dict[str, Any]:
    """Render the eight views of many meshes into ``out/<name>/view_<i>.png``.

    One scene is built for the whole run and removed at the end.

    Parameters
    ----------
    items : ``(name, vertices (V, 3) float, faces (F, 3) int)`` or ``(name, load)`` with
        ``load() -> (vertices, faces)`` (see :data:`MeshItem`; :func:`mesh_items_from_folder` and
        :func:`mesh_items_from_dataset` give the lazy form). ``name`` is a relative path without
        suffix, e.g. ``"chair/sample-0001"``, unique within a run.
    out : output folder (created).
    size, engine, samples : as for :func:`render_views`.
    progress : show a progress bar on stderr.
    overwrite : render every mesh again; otherwise a mesh whose eight views all exist is skipped
        (and not even loaded), so an interrupted run resumes where it stopped.
    total : number of items, for the progress bar (default: ``len(items)`` if it has one).

    Returns
    -------
    dict
        The manifest, also written to ``out/render_manifest.json``: ``settings`` (engine, size,
        samples, cameras, material, world, Blender version, normalisation), ``counts`` of this
        run (``total``, ``rendered``, ``skipped``, ``failed``) and ``complete: true``.

    A mesh that cannot be loaded or rendered (missing, unreadable or empty file, no faces,
    NaN/inf coordinates, a face index out of range, zero extent, a bad or repeated name) is not
    raised: it goes to ``out/render_failures.jsonl`` as one ``{"name", "reason", "detail"}`` line
    (the file holds the failures of the latest run) and the run goes on; the next run tries it
    again. Every PNG and the manifest are written to a temporary name in their folder and then
    renamed, so a file that exists is complete. Resuming into a folder whose manifest has other
    settings raises ValueError unless ``overwrite``. Nothing is printed on stdout.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if total is None and hasattr(items, "__len__"):
        total = len(items)  # type: ignore[arg-type]
    manifest_path = out / MANIFEST_NAME
    counts = {"rendered": 0, "skipped": 0, "failed": 0}
    seen: set[str] = set()
    with ViewRenderer(size, engine, samples) as renderer:
        settings = renderer.settings()
        if not overwrite and manifest_path.exists():
            _check_settings(manifest_path, settings, out)
        # settings first, before any image: a resumed run checks against them
        _write_json(manifest_path, {"settings": settings, "counts": None, "complete": False})
        with (
            open(out / FAILURES_NAME, "w", encoding="utf-8") as failures,
            task_progress(progress, description="render", fields=RENDER_COUNTS) as bar,
        ):
            task = bar.add_task("render", total=total, **counts)

            def fail(name: str, reason: str, detail: str) -> None:
                line = {"name": name, "reason": reason, "detail": detail}
                failures.write(json.dumps(line) + "\n")
                failures.flush()  # an interrupted run keeps what failed so far
                counts["failed"] += 1

            for item in items:
                raw = item[0] if isinstance(item, (tuple, list)) and item else item
                try:
                    name = _check_name(raw)
                    if name in seen:
                        raise ValueError(f"mesh name {name!r} repeated")
                    if name in (MANIFEST_NAME, FAILURES_NAME):
                        raise ValueError(f"mesh name {name!r} is reserved")
                except ValueError as e:
                    fail(str(raw), "bad_name", str(e))
                    bar.update(task, advance=1, **counts)
                    continue
                seen.add(name)
                paths = _view_paths(out / name)
                if not overwrite and all(p.is_file() for p in paths):
                    counts["skipped"] += 1
                    bar.update(task, advance=1, **counts)
                    continue
                images, failed = _try_render(renderer, item)
                if failed is not None:
                    # views left by an earlier run (incomplete, or overwrite) must not outlive
                    # a mesh that is listed as failed
                    for path in paths:
                        path.unlink(missing_ok=True)
                    fail(name, *failed)
                    bar.update(task, advance=1, **counts)
                    continue
                paths[0].parent.mkdir(parents=True, exist_ok=True)
                for path, image in zip(paths, images):
                    _write_png(path, image)
                counts["rendered"] += 1
                bar.update(task, advance=1, **counts)
    counts = {"total": sum(counts.values()), **counts}
    manifest = {"settings": settings, "counts": counts, "complete": True}
    _write_json(manifest_path, manifest)
    return manifest


def _check_settings(manifest_path: Path, settings: dict[str, Any], out: Path) -> None:
    """Raise ValueError if the folder's manifest records other settings than ``settings``."""
    try:
        previous = json.loads(manifest_path.read_text(encoding="utf-8")).get("settings")
    except (OSError, ValueError, AttributeError):
        return  # unreadable: rewritten by this run
    if previous is None:
        return
    # compare as JSON sees them (tuples are lists there)
    current = json.loads(json.dumps(settings))
    keys = current.keys() | previous.keys()
    changed = sorted(k for k in keys if current.get(k) != previous.get(k))
    if changed:
        raise ValueError(
            f"{out} holds renders made with other settings ({', '.join(changed)}): "
            "render into another folder or pass --overwrite (overwrite=True)"
        )


# --------------------------------------------------------------------------- mesh sources


def mesh_items_from_folder(folder: str | os.PathLike, up_axis: str = "z") -> list[MeshItem]:
    """The mesh files under ``folder`` as lazy :data:`MeshItem` ``(name, load)``.

    Files whose suffix (any case) is one of :data:`meshgpt_data.mesh.reading.MESH_SUFFIXES` (.obj,
    .ply, .off, .stl, .glb) are found recursively and listed sorted by relative path; ``name`` is
    that path without its suffix (``chair/sample-0001.obj`` -> ``chair/sample-0001``). A list,
    so that ``len()`` sizes the progress bar; nothing is read until ``load()``.

    ``load()`` reads the file with :func:`meshgpt_data.mesh.reading.read_mesh` (which raises
    :class:`~meshgpt_data.mesh.geometry.GeometryError` for a missing, empty or unreadable file:
    :func:`render_folder` records it) and turns ``up_axis`` onto z with the project's proper
    rotation, a cyclic permutation of the axes (``vertices[:, [2, 0, 1]]`` for ``"y"``, see
    :data:`meshgpt_data.mesh.geometry.UP_AXIS_PERMUTATIONS`). It returns ``vertices (V, 3) float64``
    (not yet normalised: rendering does that) and ``faces (F, 3) int64``.
    """
    from ..mesh.geometry import UP_AXIS_PERMUTATIONS
    from ..mesh.reading import mesh_files, read_mesh

    if up_axis not in UP_AXIS_PERMUTATIONS:
        raise ValueError(f"up_axis must be one of x, y, z, not {up_axis!r}")
    permutation = list(UP_AXIS_PERMUTATIONS[up_axis])
    root = Path(folder)
    if not root.is_dir():
        raise FileNotFoundError(f"{root} is not a folder")
    files = mesh_files(root)

    def loader(path: Path) -> Callable[[], tuple[np.ndarray, np.ndarray]]:
        def load() -> tuple[np.ndarray, np.ndarray]:
            vertices, faces = read_mesh(path)
            return vertices[:, permutation], faces

        return load

    return [(p.relative_to(root).with_suffix("").as_posix(), loader(p)) for p in files]


def mesh_items_from_dataset(
    path: str | os.PathLike,
    split: str | Iterable[str] | None = None,
    category: str | Iterable[str] | None = None,
) -> list[MeshItem]:
    """The meshes of a tokenized dataset as lazy :data:`MeshItem` ``(name, load)``.

    One mesh per model (its selected variant), filtered by ``split`` and ``category`` as
    :class:`meshgpt_data.formats.tokenized.TokenizedDataset` does, in the dataset's order. ``name`` is
    ``"<category>/<model id>"`` with every ``/`` of the id replaced by ``_`` (ids are
    ``<synset>/<model>``). ``load()`` returns the discretized vertices dequantized to their bin
    centres, ``(V, 3) float32``, and the faces, ``(F, 3) int32``.
    """
    from ..formats.tokenized import TokenizedDataset
    from ..mesh.quantize import dequantize

    dataset = TokenizedDataset(path, split=split, category=category)
    levels = dataset.levels

    def loader(mesh) -> Callable[[], tuple[np.ndarray, np.ndarray]]:
        return lambda: (dequantize(mesh.vertices, levels), mesh.faces)

    return [(f"{mesh.category}/{mesh.id.replace('/', '_')}", loader(mesh)) for mesh in dataset]


# --------------------------------------------------------------------------- contact sheet


def contact_sheet(images: list[np.ndarray], columns: int = 4) -> np.ndarray:
    """Tile views into one image, ``(rows * size, columns * size, 3) uint8`` (white padding).

    ``images`` : list of ``(size, size, 3) uint8``, e.g. the output of :func:`render_views`.
    """
    if not images:
        raise ValueError("no images")
    h, w, _ = images[0].shape
    rows = -(-len(images) // columns)
    sheet = np.full((rows * h, columns * w, 3), 255, dtype=np.uint8)
    for i, image in enumerate(images):
        r, c = divmod(i, columns)
        sheet[r * h : (r + 1) * h, c * w : (c + 1) * w] = image
    return sheet
