"""Grid images of meshes with visible triangle edges, rendered by Blender (bpy) headless.

A grid shows, per row, one model in several states (e.g. "original", "decimated", "quantized"),
so that what planar decimation and quantization did can be seen at a glance. Every cell is
rendered with the same fixed orthographic camera (a 3/4 view from the front-right and a bit
above, z up, framing the canonical unit box), the same fixed lighting and colours; labels and
column titles are drawn with Pillow.

Engine
------
``BLENDER_WORKBENCH`` (studio lighting, one colour per material) is the engine of choice: it is
fast and its output is crisp. It needs an OpenGL context; the bpy module creates one headless
through EGL, which works wherever Mesa's EGL is installed (on a machine with no GPU and no
display Mesa renders in software, llvmpipe). Blender then prints a few harmless ``EGL Error
(0x3009): EGL_BAD_MATCH`` lines to stderr. Where no EGL context can be made, Blender does not
raise: it *aborts the process* (an epoxy assertion). So before the first workbench render of a
process, ``engine="auto"`` probes workbench once in a subprocess and falls back to ``CYCLES`` on
the CPU with few samples (always available headless, a few times slower) if the probe fails.
Set ``MESHGPT_RENDER_ENGINE=workbench`` or ``=cycles`` to skip the probe.

Edges
-----
Render engines do not draw viewport overlays, so edges are drawn over the render: every edge
of the mesh is projected with the same orthographic camera and drawn by Pillow as a straight
line about ``line_width`` pixels wide (anti-aliased by drawing at 4x and downsampling), exactly
from one projected corner to the other, so a sliver triangle shows as a sliver. Hidden parts are
left out by a depth test: points along each edge, one per pixel, are visible when a ray from
the camera (Blender's BVH tree of the mesh) reaches them before any other surface. (A Wireframe
modifier, used before, puts a tube around each edge whose mitred corners shoot far out of sliver
triangles: long spikes that read as broken geometry.) Where edges are so dense that they would
cover more than :data:`MAX_EDGE_COVERAGE` of the mesh's pixels (an over-tessellated original of
thousands of faces drawn at 256 pixels turns black), the lines are drawn fainter, in proportion,
so the shading still shows; sparse meshes (decimated, quantized) keep full-strength edges.

Process hygiene
---------------
Import this module only in processes that render: bpy must be imported before pymeshlab in a
process (the two ship different libembree4 builds) and keeps one global state per process (it is
not thread-safe). Blender prints onto file descriptor 1 from C; rendering redirects fd 1 to
stderr and restores it afterwards, so stdout stays clean. Every render builds its own scene and
removes everything it created (scene, objects, meshes, materials, camera, light, world) when done.
Output is deterministic: the same input gives identical pixels (and identical PNG bytes, since the
PNG is encoded by Pillow with no timestamps).
"""

from __future__ import annotations

import contextlib
import ctypes
import math
import os
import re
import subprocess
import sys
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path

import bpy  # bpy first: see the module docstring
import numpy as np
from mathutils import Vector
from mathutils.bvhtree import BVHTree
from PIL import Image, ImageDraw, ImageFont

#: A grid cell: ``(vertices (V, 3) float, faces (F, 3) int, label str)``, or None (empty cell).
Cell = tuple[np.ndarray, np.ndarray, str] | None

WORKBENCH = "BLENDER_WORKBENCH"
CYCLES = "CYCLES"

#: Camera direction (from the origin towards the camera): azimuth from the front (-y) towards the
#: right (+x), and elevation above the xy plane, in degrees.
CAMERA_AZIMUTH = 40.0
CAMERA_ELEVATION = 25.0
CAMERA_DISTANCE = 6.0
#: The camera frames the cube [-HALF, HALF]^3 (the canonical frame's unit box, with a margin).
FRAME_HALF = 0.5
FRAME_MARGIN = 1.04

#: Linear RGB colours.
SURFACE_COLOR = (0.80, 0.87, 1.00)
#: sRGB 8-bit colours of the composed image.
EDGE_RGB = (20, 20, 26)
BACKGROUND_RGB = (255, 255, 255)
EMPTY_CELL_RGB = (244, 244, 244)
TEXT_RGB = (20, 20, 20)
GRID_LINE_RGB = (200, 200, 200)

#: Cycles fallback: samples per pixel (no denoiser: fast, deterministic).
CYCLES_SAMPLES = 16

_ENGINE_ENV = "MESHGPT_RENDER_ENGINE"
_engine_cache: str | None = None


# --------------------------------------------------------------------------- layout


def _font_px(cell_size: int) -> int:
    return max(10, round(cell_size / 22))


def _strip_height(cell_size: int) -> int:
    """Height in pixels of a label strip (under every cell) and of the title strip."""
    return _font_px(cell_size) + 2 * max(3, round(cell_size / 64))


def grid_size(
    n_rows: int, n_cols: int, cell_size: int = 320, titles: bool = False
) -> tuple[int, int]:
    """``(width, height)`` in pixels of the image that :func:`render_grid` writes.

    Each cell is ``cell_size`` x ``cell_size`` pixels of render plus a label strip below it; a
    title strip on top when ``titles`` is true.
    """
    strip = _strip_height(cell_size)
    height = n_rows * (cell_size + strip) + (strip if titles else 0)
    return n_cols * cell_size, height


def _font(px: int) -> ImageFont.ImageFont:
    try:
        return ImageFont.load_default(size=px)  # Pillow >= 10.1: a scalable FreeType font
    except (TypeError, OSError):  # older Pillow or no FreeType: the fixed bitmap font
        return ImageFont.load_default()


def _fit(draw: ImageDraw.ImageDraw, text: str, font, width: int) -> str:
    """``text``, cut with an ellipsis so that it fits ``width`` pixels."""
    if draw.textlength(text, font=font) <= width:
        return text
    while text and draw.textlength(text + "…", font=font) > width:
        text = text[:-1]
    return text + "…"


def _draw_centred(draw, box: tuple[int, int, int, int], text: str, font) -> None:
    x0, y0, x1, y1 = box
    pad = max(2, (x1 - x0) // 40)
    text = _fit(draw, text, font, x1 - x0 - 2 * pad)
    draw.text(((x0 + x1) / 2, (y0 + y1) / 2), text, fill=TEXT_RGB, font=font, anchor="mm")


# --------------------------------------------------------------------------- engine choice


_PROBE = """
import os, sys
import bpy
scene = bpy.context.scene
scene.render.engine = "BLENDER_WORKBENCH"
scene.render.resolution_x = scene.render.resolution_y = 16
scene.render.resolution_percentage = 100
scene.render.filepath = sys.argv[1]
bpy.ops.render.render(write_still=True)
sys.exit(0 if os.path.getsize(sys.argv[1]) > 0 else 1)
"""


def _probe_workbench(timeout: float = 180.0) -> bool:
    """Whether a workbench render works in a fresh process (it aborts where no GL context)."""
    with tempfile.TemporaryDirectory(prefix="meshgpt_probe_") as tmp:
        target = os.path.join(tmp, "probe.png")
        try:
            done = subprocess.run(
                [sys.executable, "-c", _PROBE, target],
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
                timeout=timeout,
                check=False,
            )
        except (OSError, subprocess.TimeoutExpired):
            return False
        return done.returncode == 0 and os.path.exists(target)


def deterministic_cycles(scene, samples: int, seed: int, **bounces) -> None:
    """Set ``scene`` to render with Cycles on the CPU the same way every time: ``samples`` per
    pixel, no adaptive sampling, no denoiser, a fixed ``seed`` (not animated), the Blackman-Harris
    pixel filter, and the bounce limits given (``max_bounces=2, glossy_bounces=0, ...``)."""
    cycles = scene.cycles
    cycles.device = "CPU"
    cycles.samples = samples
    cycles.use_adaptive_sampling = False
    cycles.use_denoising = False
    cycles.seed = seed
    cycles.use_animated_seed = False
    cycles.pixel_filter_type = "BLACKMAN_HARRIS"
    for name, value in bounces.items():
        setattr(cycles, name, value)


def render_engine(engine: str = "auto") -> str:
    """The Blender engine identifier that rendering uses: ``BLENDER_WORKBENCH`` or ``CYCLES``.

    ``engine``: ``"workbench"``, ``"cycles"`` (taken as given) or ``"auto"``: the environment
    variable ``MESHGPT_RENDER_ENGINE`` if set, else workbench if a probe render in a subprocess
    succeeds (once per process, then cached), else Cycles.
    """
    global _engine_cache
    choice = engine.strip().lower()
    if choice == "auto":
        choice = os.environ.get(_ENGINE_ENV, "auto").strip().lower() or "auto"
    if choice in ("workbench", "blender_workbench"):
        return WORKBENCH
    if choice == "cycles":
        return CYCLES
    if choice != "auto":
        raise ValueError(f"unknown render engine {engine!r}: use 'auto', 'workbench' or 'cycles'")
    if _engine_cache is None:
        _engine_cache = WORKBENCH if _probe_workbench() else CYCLES
    return _engine_cache


# --------------------------------------------------------------------------- bpy scene


@contextlib.contextmanager
def _redirect_stdout(target_fd: int) -> Iterator[None]:
    """Point file descriptor 1 at ``target_fd`` for the duration (Blender prints from C onto fd 1)."""
    libc = ctypes.CDLL(None)
    sys.stdout.flush()
    libc.fflush(None)
    saved = os.dup(1)
    try:
        os.dup2(target_fd, 1)
        yield
    finally:
        libc.fflush(None)  # C stdio buffers what Blender printed; flush it while fd 1 is redirected
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


def _stdout_to_stderr():
    """Blender's messages on fd 1 go to stderr (stdout stays machine-readable)."""
    return _redirect_stdout(2)


#: What Blender prints on fd 2 while it sets up a GPU context for workbench on a machine whose EGL
#: offers no matching configuration for its first tries; the render then works (it found one), so
#: the lines are noise. Anything else a render prints on stderr is passed on.
EGL_NOISE = re.compile(r"^EGL Error \(0x3009\): EGL_BAD_MATCH\b")


@contextlib.contextmanager
def _stderr_without_egl_noise() -> Iterator[None]:
    """Collect what is written on file descriptor 2 (Blender's C code) while the block runs, then
    pass it on without the :data:`EGL_NOISE` lines."""
    libc = ctypes.CDLL(None)
    sys.stderr.flush()
    libc.fflush(None)
    saved = os.dup(2)
    with tempfile.TemporaryFile() as captured:
        os.dup2(captured.fileno(), 2)
        try:
            yield
        finally:
            libc.fflush(None)
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            captured.seek(0)
            kept = [line for line in captured.read().decode("utf-8", "replace").splitlines(keepends=True)
                    if not EGL_NOISE.match(line)]
            if kept:
                sys.stderr.write("".join(kept))
                sys.stderr.flush()


@contextlib.contextmanager
def _render_quietly() -> Iterator[None]:
    """Drop what a render prints on fd 1: Cycles writes ~20 progress lines per image ("Fra:1
    Mem:... Sample 12/64", "Saved: ..."), which would bury the progress bar; and on fd 2 the
    :data:`EGL_NOISE` of a workbench render's first GPU context. Failures still raise."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        with _redirect_stdout(devnull), _stderr_without_egl_noise():
            yield
    finally:
        os.close(devnull)


def _camera_basis() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit vectors ``(direction to camera, camera right, camera up)``, each (3,) float64."""
    az, el = math.radians(CAMERA_AZIMUTH), math.radians(CAMERA_ELEVATION)
    d = np.array([math.cos(el) * math.sin(az), -math.cos(el) * math.cos(az), math.sin(el)])
    right = np.cross([0.0, 0.0, 1.0], d)
    right /= np.linalg.norm(right)
    up = np.cross(d, right)
    return d, right, up


def _ortho_scale() -> float:
    """Orthographic width (world units) that frames the unit box from the fixed view."""
    _, right, up = _camera_basis()
    corners = np.array(np.meshgrid(*[[-FRAME_HALF, FRAME_HALF]] * 3)).reshape(3, -1).T
    extent = max(np.ptp(corners @ right), np.ptp(corners @ up))
    return float(extent * FRAME_MARGIN)


def configure_output(scene, engine: str, size: int) -> None:
    """Engine, a square ``size`` x ``size`` transparent RGBA 8-bit PNG, no stamp or freestyle, and
    the plain sRGB view transform (no filmic/AgX look), so pixel values are reproducible."""
    r = scene.render
    r.engine = engine
    r.resolution_x = r.resolution_y = size
    r.resolution_percentage = 100
    r.film_transparent = True
    r.use_file_extension = True
    r.image_settings.file_format = "PNG"
    r.image_settings.color_mode = "RGBA"
    r.image_settings.color_depth = "8"
    r.use_stamp = False
    r.use_freestyle = False
    view = scene.view_settings
    view.view_transform = "Standard"
    view.look = "None"
    view.exposure = 0.0
    view.gamma = 1.0
    scene.display_settings.display_device = "sRGB"


#: Edge overlay: drawn at this multiple of the cell size, then downsampled (anti-aliasing).
EDGE_SUPERSAMPLING = 4

#: The most of a mesh's rendered pixels (alpha-weighted) its edge lines may cover; denser edges
#: are drawn fainter so that the sum stays at this share (see "Edges" above). Measured at 256
#: pixels on the quickstart's models: decimated and quantized meshes cover 0.23-0.34 (kept as
#: they are), the over-tessellated originals 0.77-0.88.
MAX_EDGE_COVERAGE = 0.4
#: A point of an edge is hidden when another surface lies this much (canonical units) or more
#: in front of it along the view ray.
EDGE_DEPTH_TOLERANCE = 1e-3


def mesh_edges(faces: np.ndarray) -> np.ndarray:
    """The distinct edges of the triangles, ``(E, 2) int`` (smaller index first, sorted)."""
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    pairs = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    pairs = pairs[pairs[:, 0] != pairs[:, 1]]
    return np.unique(pairs, axis=0) if len(pairs) else pairs.reshape(0, 2)


def project(vertices: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates ``(V, 2) float`` (x right, y down, in a ``size``-pixel cell) and depth
    towards the camera ``(V,) float`` of canonical-frame points, for the fixed camera."""
    d, right, up = _camera_basis()
    scale = _ortho_scale()
    v = np.asarray(vertices, dtype=np.float64)
    xy = np.c_[(v @ right / scale + 0.5) * size, (0.5 - v @ up / scale) * size]
    return xy, v @ d


def visible_edge_segments(
    vertices: np.ndarray, faces: np.ndarray, size: int
) -> list[tuple[float, float, float, float]]:
    """The visible parts of the mesh's edges as pixel segments ``(x0, y0, x1, y1)``.

    Each edge is split into pieces about one pixel long; a piece is visible when a ray from
    the camera towards its middle hits no surface more than :data:`EDGE_DEPTH_TOLERANCE` in
    front of it. Runs of visible pieces become one segment whose ends are exact projections of
    points of the edge, so a drawn edge never leaves its triangle.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    faces = faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])]
    edges = mesh_edges(faces)
    if len(edges) == 0:
        return []
    tree = BVHTree.FromPolygons(vertices.tolist(), faces.tolist(), all_triangles=True)
    d, _, _ = _camera_basis()
    toward_camera = Vector(d.tolist())
    away = -toward_camera
    reach = CAMERA_DISTANCE
    xy, _ = project(vertices, size)
    segments = []
    for a, b in edges.tolist():
        pa, pb = vertices[a], vertices[b]
        pieces = max(1, int(np.ceil(np.linalg.norm(xy[b] - xy[a]))))
        seen = []
        for k in range(pieces):
            t = (k + 0.5) / pieces
            point = Vector((pa + t * (pb - pa)).tolist())
            hit = tree.ray_cast(point + toward_camera * reach, away, reach + 1.0)
            seen.append(hit[3] is None or hit[3] >= reach - EDGE_DEPTH_TOLERANCE)
        k = 0
        while k < pieces:
            if not seen[k]:
                k += 1
                continue
            start = k
            while k < pieces and seen[k]:
                k += 1
            t0, t1 = start / pieces, k / pieces
            p0, p1 = xy[a] + t0 * (xy[b] - xy[a]), xy[a] + t1 * (xy[b] - xy[a])
            segments.append((float(p0[0]), float(p0[1]), float(p1[0]), float(p1[1])))
    return segments


def edge_overlay(
    vertices: np.ndarray, faces: np.ndarray, size: int, line_width: float = 1.3
) -> Image.Image:
    """An RGBA image of the visible edges (:func:`visible_edge_segments`), transparent elsewhere."""
    k = EDGE_SUPERSAMPLING
    canvas = Image.new("L", (size * k, size * k), 0)
    draw = ImageDraw.Draw(canvas)
    width = max(1, round(line_width * k))
    for x0, y0, x1, y1 in visible_edge_segments(vertices, faces, size):
        draw.line([(x0 * k, y0 * k), (x1 * k, y1 * k)], fill=255, width=width)
    alpha = canvas.resize((size, size), Image.Resampling.BOX)
    overlay = Image.new("RGBA", (size, size), (*EDGE_RGB, 0))
    overlay.putalpha(alpha)
    return overlay


def edge_coverage(overlay: Image.Image, surface: np.ndarray) -> float:
    """The share of the ``surface`` pixels (``(size, size) bool``) that the edge ``overlay``
    covers, alpha-weighted (1.0: every surface pixel fully under a line)."""
    if not surface.any():
        return 0.0
    alpha = np.asarray(overlay.getchannel("A"), dtype=np.float64) / 255.0
    return float(alpha[surface].mean())


def limit_edge_coverage(overlay: Image.Image, surface: np.ndarray, limit: float = MAX_EDGE_COVERAGE) -> Image.Image:
    """``overlay`` with its alpha scaled down so that :func:`edge_coverage` is at most ``limit``."""
    covered = edge_coverage(overlay, surface)
    if covered <= limit:
        return overlay
    alpha = np.asarray(overlay.getchannel("A"), dtype=np.float64) * (limit / covered)
    faint = overlay.copy()
    faint.putalpha(Image.fromarray(np.clip(np.round(alpha), 0, 255).astype(np.uint8), "L"))
    return faint


class _Scene:
    """A private bpy scene with the fixed camera, light and settings; removes all it made."""

    def __init__(self, engine: str, size: int):
        self.engine = engine
        self.size = size
        self.scene = bpy.data.scenes.new("meshgpt_render")
        self.created: list = []  # (collection, datablock) to remove, in order
        self.ortho_scale = _ortho_scale()
        self._setup()

    def _keep(self, collection, block):
        self.created.append((collection, block))
        return block

    def _setup(self) -> None:
        scene = self.scene
        configure_output(scene, self.engine, self.size)

        cam_data = self._keep(bpy.data.cameras, bpy.data.cameras.new("meshgpt_camera"))
        cam_data.type = "ORTHO"
        cam_data.ortho_scale = self.ortho_scale
        cam_data.clip_start = 0.1
        cam_data.clip_end = 2 * CAMERA_DISTANCE
        camera = self._keep(bpy.data.objects, bpy.data.objects.new("meshgpt_camera", cam_data))
        d, _, _ = _camera_basis()
        camera.location = Vector(d * CAMERA_DISTANCE)
        camera.rotation_mode = "QUATERNION"
        camera.rotation_quaternion = Vector(-d).to_track_quat("-Z", "Y")
        scene.collection.objects.link(camera)
        scene.camera = camera

        if self.engine == WORKBENCH:
            display = scene.display
            display.render_aa = "8"
            shading = display.shading
            shading.light = "STUDIO"
            # view-space studio lighting: every visible face is lit (also flipped ones, lighting
            # is two-sided); outdoor.sl gives the three sides of a box clearly different shades
            shading.studio_light = "outdoor.sl"
            shading.use_world_space_lighting = False
            shading.color_type = "MATERIAL"
            shading.show_cavity = False
            shading.show_shadows = False
            shading.show_specular_highlight = False
            shading.show_backface_culling = False
            shading.show_xray = False
        else:
            deterministic_cycles(scene, CYCLES_SAMPLES, 0, max_bounces=2, diffuse_bounces=1, glossy_bounces=0,
                                 transmission_bounces=0, transparent_max_bounces=0)
            world = self._keep(bpy.data.worlds, bpy.data.worlds.new("meshgpt_world"))
            world.use_nodes = True
            background = world.node_tree.nodes["Background"]
            background.inputs["Color"].default_value = (1.0, 1.0, 1.0, 1.0)
            background.inputs["Strength"].default_value = 0.35
            scene.world = world
            sun_data = self._keep(bpy.data.lights, bpy.data.lights.new("meshgpt_sun", "SUN"))
            sun_data.energy = 2.2
            sun_data.angle = math.radians(10.0)
            sun = self._keep(bpy.data.objects, bpy.data.objects.new("meshgpt_sun", sun_data))
            # from the front-left-above of the camera, so that the three visible sides differ
            sun.rotation_mode = "QUATERNION"
            sun.rotation_quaternion = Vector((0.35, 1.0, -1.3)).to_track_quat("-Z", "Y")
            scene.collection.objects.link(sun)

    def _material(self, name: str, rgb: tuple[float, float, float]) -> bpy.types.Material:
        mat = bpy.data.materials.new(name)
        mat.diffuse_color = (*rgb, 1.0)  # workbench, color_type MATERIAL
        mat.roughness = 1.0
        mat.specular_intensity = 0.0
        if self.engine == CYCLES:
            mat.use_nodes = True
            bsdf = mat.node_tree.nodes["Principled BSDF"]
            bsdf.inputs["Base Color"].default_value = (*rgb, 1.0)
            bsdf.inputs["Roughness"].default_value = 1.0
            bsdf.inputs["Specular IOR Level"].default_value = 0.0
        return mat

    def render(self, vertices: np.ndarray, faces: np.ndarray, target: str) -> np.ndarray:
        """Render one mesh; returns ``(size, size, 4)`` uint8 straight-alpha sRGB pixels.

        ``vertices``: (V, 3) float; ``faces``: (F, 3) int (indices into ``vertices``).
        """
        vertices = np.ascontiguousarray(vertices, dtype=np.float32).reshape(-1, 3)
        faces = np.ascontiguousarray(faces, dtype=np.int32).reshape(-1, 3)
        if len(faces) and (faces.min() < 0 or faces.max() >= len(vertices)):
            raise ValueError("faces index outside vertices")
        mesh = bpy.data.meshes.new("meshgpt_cell")
        obj = surface = None
        try:
            mesh.vertices.add(len(vertices))
            mesh.vertices.foreach_set("co", vertices.ravel())
            mesh.loops.add(faces.size)
            mesh.loops.foreach_set("vertex_index", faces.ravel())
            mesh.polygons.add(len(faces))
            mesh.polygons.foreach_set("loop_start", np.arange(0, faces.size, 3, dtype=np.int32))
            # flat shading (new faces are smooth since Blender 4.1): each triangle shows
            mesh.polygons.foreach_set("use_smooth", np.zeros(len(faces), dtype=bool))
            with _stdout_to_stderr():
                mesh.update(calc_edges=True)
                # degenerate triangles (a repeated corner) are invalid in Blender: drop them
                mesh.validate(verbose=False)
            surface = self._material("meshgpt_surface", SURFACE_COLOR)
            mesh.materials.append(surface)
            obj = bpy.data.objects.new("meshgpt_cell", mesh)
            self.scene.collection.objects.link(obj)
            self.scene.render.filepath = target
            with _render_quietly():
                bpy.ops.render.render(write_still=True, scene=self.scene.name)
            with Image.open(target) as image:
                return np.asarray(image.convert("RGBA")).copy()
        finally:
            if obj is not None:
                bpy.data.objects.remove(obj)
            bpy.data.meshes.remove(mesh)
            if surface is not None:
                bpy.data.materials.remove(surface)

    def close(self) -> None:
        bpy.data.scenes.remove(self.scene)
        for collection, block in reversed(self.created):
            collection.remove(block)
        self.created.clear()


def render_meshes(
    meshes: Sequence[tuple[np.ndarray, np.ndarray]],
    size: int = 320,
    engine: str = "auto",
    line_width: float = 1.3,
) -> list[np.ndarray]:
    """Render each mesh alone with the fixed camera and lights, on a white background.

    Parameters
    ----------
    meshes : sequence of ``(vertices (V, 3) float, faces (F, 3) int)``, in the canonical frame
        (z up, centred, longest side ~1).
    size : side of each square image in pixels.
    engine : ``"auto"``, ``"workbench"`` or ``"cycles"`` (see :func:`render_engine`).
    line_width : approximate width of the edge lines in pixels (0: no edges).

    Returns one ``(size, size, 3)`` uint8 sRGB image per mesh.
    """
    if not meshes:
        return []
    engine_id = render_engine(engine)
    images = []
    with tempfile.TemporaryDirectory(prefix="meshgpt_render_") as tmp:
        scene = _Scene(engine_id, int(size))
        try:
            for i, (vertices, faces) in enumerate(meshes):
                rgba = scene.render(vertices, faces, os.path.join(tmp, f"cell{i}.png"))
                image = Image.new("RGBA", (size, size), (*BACKGROUND_RGB, 255))
                image.alpha_composite(Image.fromarray(rgba, "RGBA"))
                if line_width > 0:
                    overlay = edge_overlay(vertices, faces, int(size), float(line_width))
                    image.alpha_composite(limit_edge_coverage(overlay, rgba[..., 3] > 0))
                images.append(np.asarray(image.convert("RGB")))
        finally:
            scene.close()
    return images


def render_grid(
    rows: Sequence[Sequence[Cell]],
    out_path: str | os.PathLike,
    cell_size: int = 320,
    titles: Sequence[str] | None = None,
    engine: str = "auto",
    line_width: float = 1.3,
) -> None:
    """Render a grid of meshes with visible edges and write it as a PNG.

    Parameters
    ----------
    rows : list of rows (e.g. one per model); each row a list of cells, each cell
        ``(vertices (V, 3) float, faces (F, 3) int, label str)`` or None for an empty cell.
        Vertices are in the canonical frame: z up, centred, longest side ~1. Rows may differ in
        length: short rows are padded with empty cells.
    out_path : where the PNG goes (parent folders are created).
    cell_size : side of each rendered cell in pixels; a label strip goes under each cell.
    titles : optional column titles, drawn in a strip on top (one per column; fewer is fine).
    engine : ``"auto"``, ``"workbench"`` or ``"cycles"`` (see :func:`render_engine`).
    line_width : approximate width of the edge lines in pixels (0: no edges).

    The image is ``grid_size(len(rows), n_cols, cell_size, bool(titles))`` pixels, RGB.
    Same input, same pixels (and PNG bytes). Nothing is printed on stdout.
    """
    cell_size = int(cell_size)
    if cell_size < 16:
        raise ValueError("cell_size must be at least 16 pixels")
    n_rows = len(rows)
    n_cols = max([len(row) for row in rows] + [len(titles) if titles else 0])
    if n_rows == 0 or n_cols == 0:
        raise ValueError("nothing to render: no rows or no columns")

    cells = [[row[c] if c < len(row) else None for c in range(n_cols)] for row in rows]
    meshes = [(cell[0], cell[1]) for row in cells for cell in row if cell is not None]
    images = iter(render_meshes(meshes, cell_size, engine=engine, line_width=line_width))

    has_titles = bool(titles)
    width, height = grid_size(n_rows, n_cols, cell_size, has_titles)
    strip = _strip_height(cell_size)
    font = _font(_font_px(cell_size))
    grid = Image.new("RGB", (width, height), BACKGROUND_RGB)
    draw = ImageDraw.Draw(grid)

    top = 0
    if has_titles:
        for c, title in enumerate(titles):
            _draw_centred(draw, (c * cell_size, 0, (c + 1) * cell_size, strip), str(title), font)
        top = strip
    for r, row in enumerate(cells):
        y = top + r * (cell_size + strip)
        for c, cell in enumerate(row):
            x = c * cell_size
            if cell is None:
                draw.rectangle([x, y, x + cell_size - 1, y + cell_size - 1], fill=EMPTY_CELL_RGB)
                continue
            grid.paste(Image.fromarray(next(images), "RGB"), (x, y))
            label = str(cell[2]) if len(cell) > 2 and cell[2] is not None else ""
            if label:
                box = (x, y + cell_size, x + cell_size, y + cell_size + strip)
                _draw_centred(draw, box, label, font)
    # thin separators between cells
    for c in range(1, n_cols):
        draw.line([(c * cell_size, top), (c * cell_size, height)], fill=GRID_LINE_RGB)
    separators = [top + r * (cell_size + strip) for r in range(1, n_rows)]
    for y in ([top] if has_titles else []) + separators:
        draw.line([(0, y), (width, y)], fill=GRID_LINE_RGB)

    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    grid.save(out_path, format="PNG")
