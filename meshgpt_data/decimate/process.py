"""Processing one model: read, clean, planar-decimation sweep, Hausdorff selection, face filter.

This is the paper's data selection (appendix, "Data / Selection") for a single shape. It imports
bpy (before pymeshlab), so it runs in worker processes; see :mod:`meshgpt_data.decimate.worker`.
"""

from __future__ import annotations

import time
from pathlib import Path

from ..blender import dissolve  # noqa: I001  (bpy must be imported before pymeshlab)
from ..formats.results import ModelResult, Variant
from ..mesh import hausdorff
from ..mesh.geometry import GeometryError, clean_mesh, make_winding_consistent, mesh_digest
from ..mesh.reading import load_clean_mesh
from .config import DecimateConfig
from .discovery import ModelEntry


def decimation_variants(vertices, faces, config: DecimateConfig, timings: dict | None = None):
    """The distinct cleaned meshes of the dissolve sweep, the original first.

    Parameters
    ----------
    vertices : (V, 3) float64, cleaned, canonical frame.
    faces : (F, 3) int64

    Returns a list of ``(angle, vertices : (V', 3) float32, faces : (F', 3) int32)``: the
    original at angle 0, then each mesh the sweep produced that differs from every earlier one,
    with the smallest angle that produced it. Variants with no face left are dropped.
    ``timings``, if given, receives the seconds spent in Blender (``dissolve``) and in cleaning
    and de-duplicating its output (``variants``).
    """
    v32 = vertices.astype("float32")
    f32 = faces.astype("int32")
    variants = [(0.0, v32, f32)]
    seen = {mesh_digest(v32, f32)}
    cleaning = 0.0
    t0 = time.perf_counter()
    for angle, v, f in dissolve.dissolve_sweep(
        v32,
        f32,
        config.angles,
        delimit=config.delimit,
        use_dissolve_boundaries=config.use_dissolve_boundaries,
        quad_method=config.quad_method,
        ngon_method=config.ngon_method,
    ):
        # Same cleaning as the source (triangulation can duplicate an existing face), but no
        # welding: Blender keeps the surviving vertices exactly where they were.
        t = time.perf_counter()
        v, f = clean_mesh(v, f, weld_tolerance=0.0, min_area=config.min_face_area)
        f = f.astype("int32")
        key = mesh_digest(v, f)
        if len(f) and key not in seen:
            seen.add(key)
            variants.append((angle, v, f))
        cleaning += time.perf_counter() - t
    if timings is not None:
        timings["dissolve"] = time.perf_counter() - t0 - cleaning
        timings["variants"] = cleaning
    return variants


def _rank(m):
    return (m[1], -len(m[3]), -m[0])  # largest distance, then fewer faces, then smaller angle


def select_variants(measured, delta: float, max_faces: int, rule: str = "paper"):
    """Apply the selection rule to ``(angle, distance, vertices, faces)`` tuples.

    ``rule="paper"``: the selected variant is the one with the largest distance still below
    ``delta`` (ties: fewer faces, then smaller angle); the original (angle 0, distance 0) always
    qualifies. ``rule="within-limit"``: the same among the variants with at most ``max_faces``
    faces, if there is one (else as "paper"). Returns ``(selected, augmentation)``: augmentation
    holds every other variant below ``delta`` with at most ``max_faces`` faces, in angle order.
    """
    below = [m for m in measured if m[1] < delta]
    fitting = [m for m in below if len(m[3]) <= max_faces]
    selected = max(fitting if rule == "within-limit" and fitting else below, key=_rank)
    augmentation = [m for m in below if m is not selected and len(m[3]) <= max_faces]
    return selected, augmentation


def orient_variants(vertices, faces, chosen):
    """Give every face of the chosen variants the winding of the source surface it lies on.

    Parameters
    ----------
    vertices : (V, 3) float, the cleaned (and reoriented) source.
    faces : (F, 3) int
    chosen : ``(angle, distance, vertices, faces)`` tuples, the selected variant first.

    Blender's dissolve does not keep orientation (see :func:`dissolve.dissolve_sweep`), so each
    face of a decimated variant is compared with the nearest source faces
    (:class:`dissolve.SourceSurface`) and reversed where they face the other way. The original
    (angle 0) is the source itself and stays as it is. Winding changes neither distance nor
    face count, so this runs after selection, on what is stored only; a variant that becomes
    equal to an earlier one is dropped. Returns ``(oriented tuples, faces reversed)``.
    """
    surface = None
    out, seen, reversed_total = [], set(), 0
    for angle, distance, v, f in chosen:
        if angle > 0:
            if surface is None:
                surface = dissolve.SourceSurface(vertices, faces)
            f, n = surface.orient(v, f)
            reversed_total += n
        key = mesh_digest(v, f)
        if key not in seen:
            seen.add(key)
            out.append((angle, distance, v, f))
    return out, reversed_total


def process_model(entry: ModelEntry, source_root: str | Path, config: DecimateConfig) -> ModelResult:
    """Run the whole selection for one model; bad input becomes a rejection, never an exception.

    The result carries the fingerprint of the bytes read (size, mtime, SHA-256) and the seconds
    of each step (``timings``, ``total`` included), for rejections too.
    """
    t0 = time.perf_counter()
    result = ModelResult(entry.id, entry.category, entry.path)
    if entry.problem:
        result.reason, result.detail = entry.reason, entry.problem
        return result
    fingerprint: dict = {}
    try:
        _select(entry, source_root, config, result, fingerprint)
    finally:
        result.source_size = fingerprint.get("size", -1)
        result.source_mtime_ns = fingerprint.get("mtime_ns", -1)
        result.source_sha256 = fingerprint.get("sha256", "")
        result.timings["total"] = time.perf_counter() - t0
    return result


def _select(entry, source_root, config: DecimateConfig, result: ModelResult, fingerprint: dict) -> None:
    t0 = time.perf_counter()
    try:
        vertices, faces, (result.source_faces, result.source_vertices) = load_clean_mesh(
            Path(source_root) / entry.path,
            up_axis=config.up_axis,
            weld_tolerance=config.weld_tolerance,
            min_face_area=config.min_face_area,
            max_source_faces=config.max_source_faces,
            fingerprint=fingerprint,
        )
    except GeometryError as e:
        result.reason, result.detail = e.reason, e.detail
        return
    t1 = time.perf_counter()
    result.timings["load"] = t1 - t0
    if config.reorient_source:
        faces, _ = make_winding_consistent(vertices, faces)
        t1 = time.perf_counter()
        result.timings["reorient"] = t1 - t0 - result.timings["load"]
    variants = decimation_variants(vertices, faces, config, result.timings)
    t2 = time.perf_counter()

    fewest = min(len(f) for _, _, f in variants)
    if fewest > config.max_faces:
        # Whatever is selected has more faces than allowed: no need to measure anything.
        result.reason = "too_many_faces"
        result.detail = (
            f"even the most decimated variant has {fewest} faces > {config.max_faces} "
            f"(source {result.source_faces} faces)"
        )
        result.timings["hausdorff"] = 0.0
        return

    meter = hausdorff.HausdorffMeter(
        vertices, faces, config.hausdorff_samples, config.hausdorff_seed
    )
    # Measure the variants that could be kept first. If none of them (the original included)
    # is below delta, the selected variant is necessarily over the face limit, whatever the
    # others measure: reject without measuring them. The outcome equals measuring everything.
    original = (0.0, 0.0, *variants[0][1:])
    small = [m for m in variants[1:] if len(m[2]) <= config.max_faces]
    large = [m for m in variants[1:] if len(m[2]) > config.max_faces]
    measured = [original]
    for angle, v, f in small:
        measured.append((angle, meter.distance(v, f, stop_at=config.delta), v, f))
    eligible = [m for m in measured if len(m[3]) <= config.max_faces]
    if not any(m[1] < config.delta for m in eligible):
        closest = min(eligible, key=lambda m: m[1])
        result.reason = "too_many_faces"
        result.detail = (
            f"no variant within delta={config.delta:g} has <= {config.max_faces} faces "
            f"(the closest that does: angle {closest[0]:g}, {len(closest[3])} faces, "
            f"Hausdorff >= {closest[1]:.4g})"
        )
        result.timings["hausdorff"] = time.perf_counter() - t2
        return
    if config.selection == "paper":  # a larger variant may be selected: measure them too
        for angle, v, f in large:
            measured.append((angle, meter.distance(v, f, stop_at=config.delta), v, f))
    measured.sort(key=lambda m: m[0])
    t3 = time.perf_counter()

    selected, augmentation = select_variants(measured, config.delta, config.max_faces, config.selection)
    if len(selected[3]) > config.max_faces:
        fits = max((m for m in eligible if m[1] < config.delta), key=_rank)
        result.within_delta = {"angle": fits[0], "faces": len(fits[3]), "hausdorff": fits[1]}
        result.reason = "too_many_faces"
        result.detail = (
            f"selected variant (angle {selected[0]:g}, Hausdorff {selected[1]:.4g}) has "
            f"{len(selected[3])} faces > {config.max_faces}; a variant within delta has "
            f"{len(fits[3])} faces (angle {fits[0]:g}, Hausdorff {fits[1]:.4g}): "
            "--select within-limit keeps it"
        )
        result.timings["hausdorff"] = t3 - t2
        return
    result.timings["hausdorff"] = t3 - t2
    stored, _ = orient_variants(vertices, faces, [selected, *augmentation])
    result.variants = [Variant(a, d, v, f) for a, d, v, f in stored]
    result.timings["orient"] = time.perf_counter() - t3
