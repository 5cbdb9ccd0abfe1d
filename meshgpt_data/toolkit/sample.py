"""Procedurally generated ShapeNetCore v2-style sample tree.

The real ShapeNetCore v2 archive is large and licence-gated, so tests, demos and CI
runs use a small stand-in written by :func:`write_sample_tree`. The tree has exactly
the ShapeNetCore v2 layout::

    root/
      taxonomy.json                      # list of {"synsetId", "name", "children", "numInstances"}
      03001627/                          # one folder per synset (chair, table, bench, lamp)
        <model_id>/                      # 32 lowercase hex characters
          models/
            model_normalized.obj
            model_normalized.mtl
            model_normalized.json        # {"id", "numVertices", "min", "max", "centroid"}
      04379243/ ...

and OBJ files that look like real ShapeNet exports rather than tidy meshes:

* a header comment, ``mtllib model_normalized.mtl``, one ``o`` / ``g`` block per part
  with its own ``usemtl``, and ``v``, ``vt``, ``vn`` lines with ``f v/vt/vn`` faces;
* vertices are split at seams: every part has its own vertices and every sharp edge
  (box sides, cylinder caps) splits them again, so the same position appears several
  times as exactly equal text (a loader has to weld them);
* mostly triangles, with some quads;
* Y up and -Z front (the ShapeNet convention), but *not* unit-normalized: every model
  gets a random overall scale (0.3 to 2.5) and a random offset;
* parts overlap and intersect like real furniture; each part is a closed or open surface
  wound counter-clockwise seen from outside (trimesh's convention);
* the ``.mtl`` names a texture (``map_Kd ../images/texture0.png``) that does not exist:
  a loader must never try to load textures.

Geometry is deliberately over-tessellated. Flat parts (seats, table tops, box legs,
cylinder caps) are split by midpoint subdivision into many coplanar triangles, so a
planar decimation (e.g. Blender's limited dissolve) has real work to do and brings
those models down to well under 800 faces. Curved parts (many-segment cylinders, cones)
decimate gradually. Some lamps (every even-indexed one, so at least one per seed when
``count >= 2``) carry a finely tessellated sphere or dome shade of about 3,500 to 5,700 faces
whose surface is genuinely curved: neighbouring faces differ by only a few degrees, but
merging them would move the surface far more than 1% of the model size, so those models
stay above 800 faces after decimation within a small error. Every model has roughly
1,500 to 8,000 triangles.

Everything is deterministic: the same ``(count, seed)`` writes byte-identical files;
model ids and shapes derive from ``(seed, synset, index)`` through hashlib.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from trimesh import creation

__all__ = ["SAMPLE_CATEGORIES", "write_sample_tree"]

SAMPLE_CATEGORIES: dict[str, str] = {
    "03001627": "chair",
    "04379243": "table",
    "02828884": "bench",
    "03636649": "lamp",
}

# Triangle budget per model (counted after triangulating quads).
_TARGET_RANGE = (2000.0, 6000.0)
_MAX_TRIANGLES = 7600
# Edges sharper than this split vertices (each box side gets its own corners).
_CREASE_RADIANS = np.radians(30.0)
_DECIMALS = 6
# Z-up build frame (front +Y) -> ShapeNet's Y-up, -Z front frame.
_TO_Y_UP = trimesh.transformations.rotation_matrix(-np.pi / 2.0, [1.0, 0.0, 0.0])


@dataclass
class _Part:
    """One named piece of a model, built in the Z-up frame (floor at z=0, front +Y).

    ``flat`` parts are over-tessellated by midpoint subdivision (which adds coplanar
    triangles only); ``quads`` parts have coplanar triangle pairs written as quads.
    """

    name: str
    mesh: trimesh.Trimesh
    material: int
    flat: bool = True
    quads: bool = False
    level: int = 0
    max_level: int = 4


# --------------------------------------------------------------------------- primitives


def _box(lo, hi) -> trimesh.Trimesh:
    """Axis-aligned box between corners ``lo`` and ``hi``, each (3,) float."""
    return creation.box(bounds=np.array([lo, hi], dtype=np.float64))


def _rod(radius: float, p0, p1, sections: int) -> trimesh.Trimesh:
    """Closed cylinder of ``radius`` from point ``p0`` to ``p1`` (each (3,) float)."""
    return creation.cylinder(
        radius=float(radius), sections=int(sections), segment=np.array([p0, p1], dtype=np.float64)
    )


def _disc(radius: float, z0: float, z1: float, sections: int, xy=(0.0, 0.0)) -> trimesh.Trimesh:
    """Vertical closed cylinder between heights ``z0`` and ``z1``."""
    x, y = xy
    return _rod(radius, [x, y, z0], [x, y, z1], sections)


def _translate(mesh: trimesh.Trimesh, offset) -> trimesh.Trimesh:
    mesh.apply_translation(np.asarray(offset, dtype=np.float64))
    return mesh


def _tilt(parts: list[_Part], angle: float, pivot) -> None:
    """Rotate ``parts`` about the X axis through ``pivot`` ((3,) float) by ``angle`` rad."""
    matrix = trimesh.transformations.rotation_matrix(angle, [1.0, 0.0, 0.0], point=pivot)
    for part in parts:
        part.mesh.apply_transform(matrix)


# --------------------------------------------------------------------------- categories


def _legs_at(
    rng: np.random.Generator,
    corners: np.ndarray,
    top: float,
    thick: float,
    kind: str,
    material: int,
    splay: float = 0.0,
) -> list[_Part]:
    """Legs from the floor to height ``top`` under ``corners``, (n, 2) float64 xy."""
    parts = []
    sections = int(rng.integers(8, 17))
    for i, (x, y) in enumerate(corners):
        if kind == "box":
            mesh = _box([x - thick / 2, y - thick / 2, 0.0], [x + thick / 2, y + thick / 2, top])
        else:
            foot = np.array([x, y]) * (1.0 + splay)
            mesh = _rod(thick / 2, [foot[0], foot[1], 0.0], [x, y, top], sections)
        parts.append(_Part(f"leg{i}", mesh, material))
    return parts


def _star_base(rng: np.random.Generator, top: float, material: int) -> list[_Part]:
    """An office-chair base: a column from the hub to ``top`` and 4 or 5 arms on the floor."""
    arms = int(rng.choice([4, 5]))
    reach, aw = rng.uniform(0.22, 0.32), rng.uniform(0.03, 0.05)
    parts = [_Part("column", _disc(rng.uniform(0.025, 0.045), 0.04, top, int(rng.integers(12, 21))), material)]
    for i, angle in enumerate(np.linspace(0.0, 2 * np.pi, arms, endpoint=False) + rng.uniform(0, np.pi)):
        arm = _box([0.0, -aw / 2, 0.01], [reach, aw / 2, 0.05])
        arm.apply_transform(trimesh.transformations.rotation_matrix(angle, [0.0, 0.0, 1.0]))
        parts.append(_Part(f"star_arm{i}", arm, material))
    return parts


def _chair(rng: np.random.Generator, index: int) -> list[_Part]:
    """Chairs and stools: legs (box, round or splayed), sled runners or an office star base; a
    solid, slatted or spindle back (none for a stool), optional arms."""
    base = str(rng.choice(["legs", "legs", "legs", "sled", "star"]))
    stool = base == "legs" and rng.random() < 0.2
    w, d = rng.uniform(0.42, 0.6), rng.uniform(0.4, 0.58)
    h, t = rng.uniform(0.4, 0.5), rng.uniform(0.03, 0.08)
    if stool:
        h = rng.uniform(0.45, 0.75)  # bar stools are taller
        r = rng.uniform(0.16, 0.22)
        w = d = 2 * r
        parts = [_Part("seat", _disc(r, h - t, h, int(rng.integers(20, 33))), 0)]
    else:
        parts = [_Part("seat", _box([-w / 2, -d / 2, h - t], [w / 2, d / 2, h]), 0)]

    kind = "box" if rng.random() < 0.5 and not stool else "cylinder"
    thick = rng.uniform(0.03, 0.055)
    inset = rng.uniform(0.01, 0.05) + thick / 2
    xs, ys = w / 2 - inset, d / 2 - inset
    if base == "legs":
        if stool:
            legs = int(rng.choice([3, 4]))
            ang = np.linspace(0.0, 2 * np.pi, legs, endpoint=False) + np.pi / 4
            corners = (w / 2 - inset) * np.column_stack([np.cos(ang), np.sin(ang)])
        else:
            corners = np.array([[-xs, -ys], [xs, -ys], [xs, ys], [-xs, ys]])
        splay = rng.uniform(0.0, 0.15) if kind == "cylinder" else 0.0
        parts += _legs_at(rng, corners, h - t + 0.005, thick, kind, 1, splay)
        if stool and rng.random() < 0.6:  # a foot ring of rungs
            zr = rng.uniform(0.15, 0.3)
            for i in range(len(corners)):
                a, b = corners[i] * 1.05, corners[(i + 1) % len(corners)] * 1.05
                parts.append(_Part(f"rung{i}", _rod(thick * 0.3, [a[0], a[1], zr], [b[0], b[1], zr], 8), 1))
    elif base == "sled":
        rr = rng.uniform(0.012, 0.02)
        for i, sx in enumerate((-1.0, 1.0)):
            x0 = sx * xs
            parts.append(_Part(f"runner{i}", _rod(rr, [x0, -ys - 0.03, rr], [x0, ys + 0.03, rr], 12), 1))
            for j, y0 in enumerate((-ys, ys)):
                parts.append(_Part(f"upright{i}{j}", _rod(rr, [x0, y0, rr], [x0, y0 * 0.8, h - t + 0.005], 12), 1))
    else:
        parts += _star_base(rng, h - t + 0.005, 1)
    if stool:
        return parts

    bh, bt = rng.uniform(0.35, 0.6), rng.uniform(0.02, 0.05)
    y0 = -d / 2
    back: list[_Part] = []
    back_kind = str(rng.choice(["solid", "slats", "spindles"]))
    if back_kind == "solid":
        back.append(_Part("back", _box([-w / 2, y0, h - 0.005], [w / 2, y0 + bt, h + bh]), 0))
    else:
        pw = rng.uniform(0.03, 0.05)
        for i, sx in enumerate((-1.0, 1.0)):
            x0 = sx * (w / 2 - pw / 2)
            post = _box([x0 - pw / 2, y0, h - t], [x0 + pw / 2, y0 + bt, h + bh])
            back.append(_Part(f"back_post{i}", post, 1))
        if back_kind == "slats":
            slats = int(rng.integers(2, 6))
            sh = rng.uniform(0.03, 0.07)
            for i, z in enumerate(np.linspace(h + 0.12, h + bh - sh, slats)):
                lo = [-w / 2 + pw * 0.5, y0 + bt * 0.2, z]
                slat = _box(lo, [w / 2 - pw * 0.5, y0 + bt * 0.8, z + sh])
                back.append(_Part(f"back_slat{i}", slat, 0))
        else:  # a top rail over vertical spindles
            rail = rng.uniform(0.04, 0.08)
            back.append(_Part("back_rail", _box([-w / 2 + pw * 0.5, y0, h + bh - rail], [w / 2 - pw * 0.5, y0 + bt, h + bh]), 0))
            spindles = int(rng.integers(2, 7))
            for i, x in enumerate(np.linspace(-w / 2 + pw * 1.5, w / 2 - pw * 1.5, spindles)):
                sp = _rod(rng.uniform(0.006, 0.012), [x, y0 + bt / 2, h], [x, y0 + bt / 2, h + bh - rail + 0.005], 8)
                back.append(_Part(f"back_spindle{i}", sp, 1))
    _tilt(back, rng.uniform(0.0, np.radians(12.0)), [0.0, y0, h])
    parts += back

    if rng.random() < 0.35:
        az = h + rng.uniform(0.18, 0.26)
        aw = rng.uniform(0.04, 0.07)
        for i, sx in enumerate((-1.0, 1.0)):
            x0 = sx * (w / 2 - aw / 2)
            board = _box([x0 - aw / 2, y0, az], [x0 + aw / 2, d / 2 * 0.85, az + 0.025])
            parts.append(_Part(f"arm{i}", board, 0))
            support = _rod(0.012, [x0, d / 2 * 0.7, h - 0.005], [x0, d / 2 * 0.7, az + 0.005], 12)
            parts.append(_Part(f"arm_support{i}", support, 1))
    return parts


def _table(rng: np.random.Generator, index: int) -> list[_Part]:
    h, t = rng.uniform(0.65, 0.78), rng.uniform(0.025, 0.06)
    round_top = rng.random() < 0.4
    parts: list[_Part] = []
    if round_top:
        r = rng.uniform(0.35, 0.6)
        top = _disc(r, h - t, h, int(rng.integers(32, 49)))
        legs = int(rng.choice([1, 3, 4]))
        reach = r * 0.65
    else:
        l, d = rng.uniform(0.8, 1.6), rng.uniform(0.5, 1.0)
        top = _box([-l / 2, -d / 2, h - t], [l / 2, d / 2, h])
        legs = int(rng.choice([1, 2, 4, 4]))
    parts.append(_Part("top", top, 0))
    under = h - t + 0.005

    if legs == 1:
        pr = rng.uniform(0.04, 0.08)
        parts.append(_Part("pedestal", _disc(pr, 0.02, under, int(rng.integers(16, 33))), 1))
        if rng.random() < 0.5:
            base = _disc(rng.uniform(0.2, 0.3), 0.0, 0.03, int(rng.integers(24, 33)))
            parts.append(_Part("base", base, 1))
        else:
            arm = rng.uniform(0.2, 0.32)
            parts.append(_Part("foot0", _box([-arm, -0.03, 0.0], [arm, 0.03, 0.04]), 1))
            parts.append(_Part("foot1", _box([-0.03, -arm, 0.0], [0.03, arm, 0.04]), 1))
    elif legs == 2:
        # Trestle: two panel legs joined by a stretcher.
        pt = rng.uniform(0.03, 0.06)
        for i, sx in enumerate((-1.0, 1.0)):
            x0 = sx * (l / 2 - rng.uniform(0.08, 0.15))
            panel = _box([x0 - pt / 2, -d / 2 * 0.8, 0.0], [x0 + pt / 2, d / 2 * 0.8, under])
            parts.append(_Part(f"panel{i}", panel, 1))
        zs = rng.uniform(0.12, 0.3)
        stretcher = _box([-l / 2 + 0.1, -0.03, zs], [l / 2 - 0.1, 0.03, zs + 0.06])
        parts.append(_Part("stretcher", stretcher, 1))
    else:
        kind = "box" if rng.random() < 0.5 else "cylinder"
        thick = rng.uniform(0.035, 0.07)
        if round_top:
            ang = np.linspace(0.0, 2 * np.pi, legs, endpoint=False) + np.pi / 4
            corners = reach * np.column_stack([np.cos(ang), np.sin(ang)])
            kind = "cylinder"
        else:
            inset = rng.uniform(0.02, 0.1) + thick / 2
            xs, ys = l / 2 - inset, d / 2 - inset
            corners = np.array([[-xs, -ys], [xs, -ys], [xs, ys], [-xs, ys]])
        splay = rng.uniform(0.0, 0.2) if kind == "cylinder" else 0.0
        parts += _legs_at(rng, corners, under, thick, kind, 1, splay)
        if not round_top and rng.random() < 0.5:
            ah = rng.uniform(0.06, 0.12)
            at = 0.02
            z1 = h - t + 0.002
            for i, y in enumerate((-ys, ys)):
                apron = _box([-xs, y - at / 2, z1 - ah], [xs, y + at / 2, z1])
                parts.append(_Part(f"apron{i}", apron, 0))
        if not round_top and rng.random() < 0.3:
            zs = rng.uniform(0.12, 0.25)
            parts.append(_Part("shelf", _box([-xs, -ys, zs], [xs, ys, zs + 0.02]), 0))
    return parts


def _bench(rng: np.random.Generator, index: int) -> list[_Part]:
    l, d = rng.uniform(1.0, 1.8), rng.uniform(0.3, 0.45)
    h, t = rng.uniform(0.4, 0.48), rng.uniform(0.04, 0.08)
    parts: list[_Part] = []
    if rng.random() < 0.5:
        parts.append(_Part("seat", _box([-l / 2, -d / 2, h - t], [l / 2, d / 2, h]), 0))
    else:
        slats = int(rng.integers(3, 6))
        edges = np.linspace(-d / 2, d / 2, slats + 1)
        gap = (edges[1] - edges[0]) * 0.12
        for i in range(slats):
            slat = _box([-l / 2, edges[i] + gap, h - t], [l / 2, edges[i + 1] - gap, h])
            parts.append(_Part(f"seat_slat{i}", slat, 0))
    under = h - t + 0.005

    if rng.random() < 0.5:
        pt = rng.uniform(0.04, 0.07)
        for i, sx in enumerate((-1.0, 1.0)):
            x0 = sx * (l / 2 - rng.uniform(0.05, 0.15))
            panel = _box([x0 - pt / 2, -d / 2 * 0.9, 0.0], [x0 + pt / 2, d / 2 * 0.9, under])
            parts.append(_Part(f"panel{i}", panel, 1))
    else:
        kind = "box" if rng.random() < 0.6 else "cylinder"
        thick = rng.uniform(0.035, 0.06)
        xs, ys = l / 2 - 0.06, d / 2 - 0.04
        xcols = [-xs, 0.0, xs] if l > 1.4 else [-xs, xs]
        corners = np.array([[x, y] for x in xcols for y in (-ys, ys)])
        parts += _legs_at(rng, corners, under, thick, kind, 1, 0.0)

    if rng.random() < 0.5:
        bh = rng.uniform(0.3, 0.45)
        y0 = -d / 2
        back: list[_Part] = []
        for i, sx in enumerate((-1.0, 1.0)):
            x0 = sx * (l / 2 - 0.08)
            post = _box([x0 - 0.025, y0, h - t], [x0 + 0.025, y0 + 0.04, h + bh])
            back.append(_Part(f"back_post{i}", post, 1))
        boards = int(rng.integers(1, 4))
        bsz = bh / (boards + 1)
        for i in range(boards):
            z = h + bh - (i + 1) * bsz * 1.1 + bsz * 0.1
            board = _box([-l / 2, y0 + 0.005, z], [l / 2, y0 + 0.035, z + bsz * 0.8])
            back.append(_Part(f"back_board{i}", board, 0))
        _tilt(back, rng.uniform(0.0, np.radians(10.0)), [0.0, y0, h])
        parts += back
    return parts


def _lamp(rng: np.random.Generator, index: int) -> list[_Part]:
    """Lamps: a round or square base, a pole, and a globe, dome (smooth: even indices), cone or
    drum shade; faceted-shade lamps may be desk lamps whose shade hangs from an angled arm."""
    smooth = index % 2 == 0
    globe = smooth and rng.random() < 0.5
    rb, hb = rng.uniform(0.08, 0.15), rng.uniform(0.02, 0.05)
    if not smooth and rng.random() < 0.4:
        base = _box([-rb, -rb * rng.uniform(0.7, 1.0), 0.0], [rb, rb, hb])
    else:
        base = _disc(rb, 0.0, hb, int(rng.integers(32, 49)))
    parts = [_Part("base", base, 1, max_level=2)]
    # A globe sits on a short pole so that it is a large part of the model.
    hp = rng.uniform(0.28, 0.42) if globe else rng.uniform(0.5, 0.75)
    pole = _disc(rng.uniform(0.008, 0.015), hb - 0.002, hp, int(rng.integers(12, 21)))
    parts.append(_Part("pole", pole, 1, max_level=3))

    if smooth:
        if globe:
            # Globe: a finely tessellated icosphere (5,120 faces).
            rs = rng.uniform(0.17, 0.24)
            sphere = creation.icosphere(subdivisions=4, radius=rs)
            sphere = _translate(sphere, [0.0, 0.0, hp + rs * 0.85])
            parts.append(_Part("shade", sphere, 0, flat=False))
        else:
            # Dome shade opening downwards: an open surface of revolution plus a rim torus.
            rs = rng.uniform(0.15, 0.22)
            hs = rs * rng.uniform(0.6, 1.0)
            rings, sections = int(rng.integers(28, 37)), int(rng.integers(64, 81))
            theta = np.linspace(0.0, np.pi / 2, rings + 1)
            profile = np.column_stack([rs * np.cos(theta), hs * np.sin(theta)])
            profile[-1, 0] = 0.0  # the pole sits exactly on the axis
            z0 = hp - hs * 0.55
            dome = _translate(creation.revolve(profile, sections=sections), [0.0, 0.0, z0])
            parts.append(_Part("shade", dome, 0, flat=False))
            tube = rng.uniform(0.006, 0.012)
            rim = creation.torus(rs, tube, major_sections=40, minor_sections=16)
            parts.append(_Part("rim", _translate(rim, [0.0, 0.0, z0]), 2, flat=False))
    else:
        rs = rng.uniform(0.12, 0.21)
        hs = rng.uniform(0.12, 0.25)
        z0 = hp - hs * 0.6
        sections = int(rng.integers(24, 49))
        if rng.random() < 0.5:
            shade = creation.cone(radius=rs, height=hs, sections=sections)
            shade = _translate(shade, [0.0, 0.0, z0])
        else:
            # Open drum/frustum shade: a surface of revolution of one straight segment.
            top = rs * rng.uniform(0.5, 0.95)
            profile = np.array([[rs, 0.0], [top, hs]])
            shade = _translate(creation.revolve(profile, sections=sections), [0.0, 0.0, z0])
        if rng.random() < 0.4:
            # Desk lamp: an arm from the pole's top reaches forward; the shade hangs at its end, tilted.
            reach, rise = rng.uniform(0.2, 0.4), rng.uniform(-0.05, 0.15)
            arm_r = rng.uniform(0.008, 0.014)
            parts.append(_Part("arm", _rod(arm_r, [0.0, 0.0, hp], [0.0, reach, hp + rise], 12), 1, max_level=3))
            shade.apply_translation([0.0, reach, rise + hs * 0.6 - hs * 0.2])
            tilt = trimesh.transformations.rotation_matrix(rng.uniform(0.2, 0.7), [1.0, 0.0, 0.0],
                                                           point=[0.0, reach, hp + rise])
            shade.apply_transform(tilt)
        parts.append(_Part("shade", shade, 0, max_level=3))
    return parts


_BUILDERS = {"03001627": _chair, "04379243": _table, "02828884": _bench, "03636649": _lamp}


# --------------------------------------------------------------------------- low-poly categories
#
# ``low_poly=True``: the same four categories built from two to four closed parts (boxes, and a
# low-sided pyramid or frustum for the lamp shade), written without over-tessellation: 24 to 48
# triangles per model. A family small enough for a model to learn on a CPU in minutes (the micro
# benchmark, pipelines/micro_meshgpt.sh), continuous in every size. Parts are chunky: none is
# thinner than about 1/16 of the model's longest side, two bins of a 5-bit grid, so coarse
# quantization keeps every box a box.


def _low_poly_table(rng: np.random.Generator, index: int) -> list[_Part]:
    """A box top on a pedestal (a column, with a square foot half of the time) or on two trestle
    panels."""
    h, t = rng.uniform(0.6, 0.8), rng.uniform(0.06, 0.12)
    l, d = rng.uniform(0.7, 1.4), rng.uniform(0.5, 1.0)
    parts = [_Part("top", _box([-l / 2, -d / 2, h - t], [l / 2, d / 2, h]), 0)]
    under = h - t + 0.005
    if rng.random() < 0.5:
        cw = rng.uniform(0.1, 0.25) * min(l, d) / 0.5
        foot = rng.random() < 0.5
        fh = rng.uniform(0.06, 0.12) if foot else 0.0
        parts.append(_Part("column", _box([-cw / 2, -cw / 2, max(fh - 0.005, 0.0)], [cw / 2, cw / 2, under]), 1))
        if foot:
            fw = rng.uniform(0.45, 0.8) * min(l, d)
            parts.append(_Part("foot", _box([-fw / 2, -fw / 2, 0.0], [fw / 2, fw / 2, fh]), 1))
    else:
        pt = rng.uniform(0.07, 0.12)
        for i, sx in enumerate((-1.0, 1.0)):
            x0 = sx * (l / 2 - rng.uniform(0.05, 0.2))
            panel = _box([x0 - pt / 2, -d / 2 * rng.uniform(0.7, 0.95), 0.0], [x0 + pt / 2, d / 2 * 0.85, under])
            parts.append(_Part(f"panel{i}", panel, 1))
    return parts


def _low_poly_chair(rng: np.random.Generator, index: int) -> list[_Part]:
    """A box seat on two side panels with a solid back, tilted a little; a quarter are backless
    stools on a column and foot."""
    w, d = rng.uniform(0.4, 0.6), rng.uniform(0.4, 0.6)
    if rng.random() < 0.25:
        h, t = rng.uniform(0.55, 0.8), rng.uniform(0.06, 0.1)
        cw, fw, fh = rng.uniform(0.08, 0.15), rng.uniform(0.3, 0.5), rng.uniform(0.05, 0.1)
        return [_Part("seat", _box([-w / 2, -d / 2, h - t], [w / 2, d / 2, h]), 0),
                _Part("column", _box([-cw / 2, -cw / 2, fh - 0.005], [cw / 2, cw / 2, h - t + 0.005]), 1),
                _Part("foot", _box([-fw / 2, -fw / 2, 0.0], [fw / 2, fw / 2, fh]), 1)]
    h, t = rng.uniform(0.4, 0.5), rng.uniform(0.06, 0.1)
    parts = [_Part("seat", _box([-w / 2, -d / 2, h - t], [w / 2, d / 2, h]), 0)]
    pt = rng.uniform(0.06, 0.1)
    for i, sx in enumerate((-1.0, 1.0)):
        x0 = sx * (w / 2 - pt / 2 - rng.uniform(0.0, 0.04))
        panel = _box([x0 - pt / 2, -d / 2 * rng.uniform(0.8, 1.0), 0.0], [x0 + pt / 2, d / 2 * rng.uniform(0.8, 1.0), h - t + 0.005])
        parts.append(_Part(f"side{i}", panel, 1))
    bh, bt = rng.uniform(0.35, 0.6), rng.uniform(0.06, 0.1)
    y0 = -d / 2
    back = [_Part("back", _box([-w / 2, y0, h - 0.005], [w / 2, y0 + bt, h + bh]), 0)]
    _tilt(back, rng.uniform(0.0, np.radians(12.0)), [0.0, y0, h])
    return parts + back


def _low_poly_bench(rng: np.random.Generator, index: int) -> list[_Part]:
    """A long box seat on two panels; half of them with a back board standing on the seat."""
    l, d = rng.uniform(0.9, 1.4), rng.uniform(0.35, 0.55)
    h, t = rng.uniform(0.38, 0.5), rng.uniform(0.07, 0.12)
    parts = [_Part("seat", _box([-l / 2, -d / 2, h - t], [l / 2, d / 2, h]), 0)]
    pt = rng.uniform(0.07, 0.12)
    for i, sx in enumerate((-1.0, 1.0)):
        x0 = sx * (l / 2 - rng.uniform(0.04, 0.2))
        parts.append(_Part(f"panel{i}", _box([x0 - pt / 2, -d / 2 * 0.9, 0.0], [x0 + pt / 2, d / 2 * 0.9, h - t + 0.005]), 1))
    if rng.random() < 0.5:
        bh, bt, y0 = rng.uniform(0.2, 0.4), rng.uniform(0.07, 0.1), -d / 2
        back = [_Part("back", _box([-l / 2 * rng.uniform(0.8, 1.0), y0, h - 0.005], [l / 2 * rng.uniform(0.8, 1.0), y0 + bt, h + bh]), 0)]
        _tilt(back, rng.uniform(0.0, np.radians(10.0)), [0.0, y0, h])
        parts += back
    return parts


def _low_poly_lamp(rng: np.random.Generator, index: int) -> list[_Part]:
    """A box base, a square pole and a closed pyramid or frustum shade of 4 to 6 sides."""
    rb, hb = rng.uniform(0.12, 0.2), rng.uniform(0.04, 0.08)
    hp, pw = rng.uniform(0.4, 0.7), rng.uniform(0.05, 0.08)
    parts = [_Part("base", _box([-rb, -rb * rng.uniform(0.7, 1.0), 0.0], [rb, rb, hb]), 1),
             _Part("pole", _box([-pw / 2, -pw / 2, hb - 0.005], [pw / 2, pw / 2, hp]), 1)]
    rs, hs = rng.uniform(0.14, 0.24), rng.uniform(0.12, 0.25)
    sections = int(rng.integers(4, 7))
    z0 = hp - hs * 0.6
    if rng.random() < 0.5:
        shade = creation.cone(radius=rs, height=hs, sections=sections)
    else:
        top = rs * rng.uniform(0.4, 0.8)
        shade = creation.revolve(np.array([[0.0, 0.0], [rs, 0.0], [top, hs], [0.0, hs]]), sections=sections)
    shade.apply_transform(trimesh.transformations.rotation_matrix(np.pi / sections, [0.0, 0.0, 1.0]))
    parts.append(_Part("shade", _translate(shade, [0.0, 0.0, z0]), 0))
    return parts


_LOW_POLY_BUILDERS = {"03001627": _low_poly_chair, "04379243": _low_poly_table, "02828884": _low_poly_bench,
                      "03636649": _low_poly_lamp}


# --------------------------------------------------------------------------- tessellation


def _triangle_count(parts: list[_Part]) -> int:
    return int(sum(len(p.mesh.faces) for p in parts))


def _over_tessellate(parts: list[_Part], rng: np.random.Generator) -> None:
    """Midpoint-subdivide flat parts, coarsest first, until a random triangle target.

    Subdivision only adds coplanar triangles to flat pieces, so a planar decimation can
    dissolve it again. The total stays under ``_MAX_TRIANGLES``.
    """
    target = rng.uniform(*_TARGET_RANGE)
    while _triangle_count(parts) < target:
        total = _triangle_count(parts)
        candidates = [
            p
            for p in parts
            if p.flat and p.level < p.max_level and total + 3 * len(p.mesh.faces) <= _MAX_TRIANGLES
        ]
        if not candidates:
            break
        coarsest = max(candidates, key=lambda p: float(p.mesh.edges_unique_length.mean()))
        coarsest.mesh = coarsest.mesh.subdivide()
        coarsest.level += 1


# --------------------------------------------------------------------------- OBJ export


def _component_labels(edges: np.ndarray, count: int) -> np.ndarray:
    """Connected-component labels by hooking and pointer jumping (no scipy needed).

    Parameters
    ----------
    edges : (e, 2) int64
      Undirected edges between nodes.
    count : int
      Number of nodes.

    Returns
    ----------
    labels : (count,) int64
      For every node the smallest node index in its component.
    """
    labels = np.arange(count, dtype=np.int64)
    if len(edges) == 0:
        return labels
    a, b = edges[:, 0], edges[:, 1]
    while True:
        low = np.minimum(labels[a], labels[b])
        new = labels.copy()
        for target in (a, b, labels[a], labels[b]):
            np.minimum.at(new, target, low)
        while True:
            jumped = new[new]
            if np.array_equal(jumped, new):
                break
            new = jumped
        if np.array_equal(new, labels):
            return labels
        labels = new


def _split_seams(mesh: trimesh.Trimesh):
    """Split vertices at sharp edges, like an exporter writing per-face-group vertices.

    Faces are grouped into smooth patches joined across edges flatter than
    ``_CREASE_RADIANS``; each patch gets its own copy of its vertices.

    Returns
    ----------
    vertices : (n, 3) float64
      Vertex positions, patch after patch.
    normals : (n, 3) float64
      Unit vertex normals, area-weighted over each vertex's faces within its patch.
    faces : (m, 3) int64
      Triangles indexing ``vertices``, same order and winding as ``mesh.faces``.
    """
    faces = mesh.faces
    adjacency = mesh.face_adjacency
    smooth = adjacency[mesh.face_adjacency_angles < _CREASE_RADIANS]
    labels = _component_labels(smooth, len(faces))
    corner_vertex = faces.ravel().astype(np.int64)
    corner_patch = np.repeat(labels.astype(np.int64), 3)
    key = corner_patch * len(mesh.vertices) + corner_vertex
    unique, first, inverse = np.unique(key, return_index=True, return_inverse=True)
    vertices = mesh.vertices[corner_vertex[first]]
    weighted = mesh.face_normals * mesh.area_faces[:, None]
    normals = np.zeros((len(unique), 3))
    np.add.at(normals, inverse, np.repeat(weighted, 3, axis=0))
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    normals = np.divide(normals, length, out=np.zeros_like(normals), where=length > 0)
    return vertices, normals, inverse.reshape(-1, 3)


def _pair_quads(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Join coplanar triangle pairs that share their longest edge into quads.

    Parameters
    ----------
    vertices : (n, 3) float64
      Vertex positions.
    faces : (m, 3) int64
      Triangles, counter-clockwise from outside.

    Returns
    ----------
    triangles : (p, 3) int64
      Triangles left unpaired.
    quads : (q, 4) int64
      Quads ``(c1, a, c2, b)`` with the winding of their two triangles.
    """
    m = len(faces)
    corners = vertices[faces]
    lengths = np.linalg.norm(np.roll(corners, -1, axis=1) - corners, axis=2)
    j = np.argmax(lengths, axis=1)
    rows = np.arange(m)
    a, b, c = faces[rows, j], faces[rows, (j + 1) % 3], faces[rows, (j + 2) % 3]
    key = np.minimum(a, b) * (len(vertices) + 1) + np.maximum(a, b)
    order = np.argsort(key, kind="stable")
    same = np.flatnonzero(key[order][1:] == key[order][:-1])
    f1, f2 = order[same], order[same + 1]
    # Manifold pairs only (a key seen exactly twice), opposite edge direction, coplanar.
    _, key_index, key_count = np.unique(key, return_inverse=True, return_counts=True)
    ok = (key_count[key_index.reshape(-1)[f1]] == 2) & (a[f1] == b[f2]) & (b[f1] == a[f2])
    normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-300)
    ok &= np.einsum("ij,ij->i", normal[f1], normal[f2]) > 1.0 - 1e-9
    f1, f2 = f1[ok], f2[ok]
    quads = np.column_stack([c[f1], a[f1], c[f2], b[f1]])
    used = np.zeros(m, dtype=bool)
    used[f1] = used[f2] = True
    return faces[~used], quads


def _fmt(rows: np.ndarray, prefix: str) -> list[str]:
    fmt = prefix + " " + " ".join(["%.6f"] * rows.shape[1])
    return [fmt % tuple(r) for r in rows.tolist()]


def _clean(values: np.ndarray) -> np.ndarray:
    """Round to the written precision; ``+ 0.0`` turns ``-0.0`` into ``0.0``."""
    return np.round(values, _DECIMALS) + 0.0


def _faces_text(polys: np.ndarray, v: np.ndarray, vt: np.ndarray, vn: np.ndarray) -> list[str]:
    """``f v/vt/vn ...`` lines for (k, 3) or (k, 4) int64 corner indices (0-based into v/vt/vn)."""
    cols = polys.shape[1]
    table = np.stack([v[polys] + 1, vt[polys] + 1, vn[polys] + 1], axis=2).reshape(len(polys), -1)
    fmt = "f " + " ".join(["%d/%d/%d"] * cols)
    return [fmt % tuple(r) for r in table.tolist()]


def _obj_text(parts: list[_Part], header: list[str], extent: float):
    """Render the OBJ and return ``(text, (n, 3) float64 written positions)``."""
    lines = [f"# {line}" for line in header] + ["", "mtllib model_normalized.mtl"]
    v_off = vt_off = vn_off = 0
    written = []
    for number, part in enumerate(parts):
        vertices, normals, faces = _split_seams(part.mesh)
        vertices = _clean(vertices)
        normals = _clean(normals)
        # Box-projected texture coordinates, from the dominant normal axis.
        axis = np.argmax(np.abs(normals), axis=1)
        uv_axes = np.array([[2, 1], [0, 2], [0, 1]])[axis]
        uv = _clean(np.take_along_axis(vertices, uv_axes, axis=1) / extent)
        uv_unique, uv_index = np.unique(uv, axis=0, return_inverse=True)
        vn_unique, vn_index = np.unique(normals, axis=0, return_inverse=True)
        uv_index = uv_index.reshape(-1) + vt_off
        vn_index = vn_index.reshape(-1) + vn_off

        name = f"mesh{number + 1}_{part.name}"
        lines += ["", f"o {name}", f"g {name}-geometry"]
        lines += _fmt(vertices, "v")
        lines += _fmt(uv_unique, "vt")
        lines += _fmt(vn_unique, "vn")
        lines += [f"usemtl material_{part.material}", "s 1" if not part.flat else "s off"]
        if part.quads:
            triangles, quads = _pair_quads(vertices, faces)
        else:
            triangles, quads = faces, np.zeros((0, 4), dtype=np.int64)
        local = np.arange(len(vertices))
        for polys in (triangles, quads):
            if len(polys):
                lines += _faces_text(polys, local + v_off, uv_index, vn_index)
        v_off += len(vertices)
        vt_off += len(uv_unique)
        vn_off += len(vn_unique)
        written.append(vertices)
    return "\n".join(lines) + "\n", np.concatenate(written)


def _mtl_text(rng: np.random.Generator, materials: int) -> str:
    lines = ["# ShapeNetCore v2-style sample material library (meshgpt_data.toolkit.sample)"]
    for k in range(materials):
        kd = _clean(rng.uniform(0.05, 0.95, size=3))
        lines += [
            "",
            f"newmtl material_{k}",
            "Ka 0.100000 0.100000 0.100000",
            "Kd %.6f %.6f %.6f" % tuple(kd),
            "Ks 0.200000 0.200000 0.200000",
            "Ns 20.000000",
            "d 1.000000",
            "illum 2",
        ]
        if k == 0:
            # ShapeNet v2 keeps textures in ../images/; this one deliberately does not exist.
            lines.append("map_Kd ../images/texture0.png")
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------- public API


def _write(path: Path, text: str) -> None:
    path.write_text(text, encoding="utf-8", newline="\n")


def _digest(seed: int, synset: str, index: int, salt: str) -> str:
    text = f"meshgpt-sample/{salt}/{seed}/{synset}/{index}"
    return hashlib.md5(text.encode(), usedforsecurity=False).hexdigest()


def _build_model(synset: str, index: int, seed: int, low_poly: bool = False) -> tuple[list[_Part], np.random.Generator]:
    rng = np.random.default_rng(int(_digest(seed, synset, index, "low-poly-rng" if low_poly else "rng"), 16))
    if low_poly:
        parts = _LOW_POLY_BUILDERS[synset](rng, index)
    else:
        parts = _BUILDERS[synset](rng, index)
        _over_tessellate(parts, rng)
    # One or two small flat parts are written with quads; the rest stays triangles.
    total = _triangle_count(parts)
    small = [p for p in parts if p.flat and len(p.mesh.faces) <= 0.15 * total]
    small = small or [min(parts, key=lambda p: len(p.mesh.faces))]
    picks = rng.choice(len(small), size=min(len(small), int(rng.integers(1, 3))), replace=False)
    for k in np.sort(picks):
        small[int(k)].quads = True
    # ShapeNet frame (Y up, -Z front), random overall scale and offset: not unit-normalized.
    scale = rng.uniform(0.3, 2.5)
    matrix = trimesh.transformations.scale_matrix(scale)
    matrix[:3, 3] = rng.uniform(-0.4, 0.4, size=3) * scale
    matrix = matrix @ _TO_Y_UP
    for p in parts:
        p.mesh.apply_transform(matrix)
    return parts, rng


def _write_model(directory: Path, synset: str, model: str, index: int, seed: int, low_poly: bool = False) -> None:
    parts, rng = _build_model(synset, index, seed, low_poly)
    bounds = np.array([p.mesh.bounds for p in parts])
    extent = float((bounds[:, 1].max(axis=0) - bounds[:, 0].min(axis=0)).max())
    header = [
        "ShapeNetCore v2-style sample model (procedurally generated by meshgpt_data.toolkit.sample)",
        f"synset {synset} ({SAMPLE_CATEGORIES[synset]}) model {model}",
    ]
    obj, vertices = _obj_text(parts, header, extent)
    materials = 1 + max(p.material for p in parts)
    mtl = _mtl_text(rng, materials)
    info = {
        "id": model,
        "numVertices": int(len(vertices)),
        "min": [float(x) for x in _clean(vertices.min(axis=0))],
        "max": [float(x) for x in _clean(vertices.max(axis=0))],
        "centroid": [float(x) for x in _clean(vertices.mean(axis=0))],
    }
    directory.mkdir(parents=True, exist_ok=True)
    _write(directory / "model_normalized.obj", obj)
    _write(directory / "model_normalized.mtl", mtl)
    _write(directory / "model_normalized.json", json.dumps(info) + "\n")


def write_sample_tree(root: str | os.PathLike, count: int = 3, seed: int = 0, low_poly: bool = False) -> list[str]:
    """Write a procedurally generated ShapeNetCore v2-style tree under ``root``.

    Parameters
    ----------
    root
      Folder to write into; created if missing. Existing sample files are overwritten,
      other files are left alone.
    count
      Models per category (chair, table, bench, lamp); ``count >= 2`` includes at least
      one lamp with a finely tessellated curved shade.
    seed
      Any integer; the same ``(count, seed, low_poly)`` writes byte-identical files.
    low_poly
      Build each model from two to four closed parts (boxes and a low-sided lamp shade), without
      over-tessellation (24 to 48 triangles; see the low-poly builders above) instead of the
      over-tessellated furniture.

    Returns
    ----------
    models : list[str]
      The model ids written, ``"<synset>/<model_id>"``, sorted.
    """
    if count < 0:
        raise ValueError(f"count must be >= 0, got {count}")
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    written = []
    taxonomy = []
    for synset in SAMPLE_CATEGORIES:
        for index in range(count):
            model = _digest(seed, synset, index, "low-poly-id" if low_poly else "id")
            _write_model(root / synset / model / "models", synset, model, index, seed, low_poly)
            written.append(f"{synset}/{model}")
        name = SAMPLE_CATEGORIES[synset]
        taxonomy.append({"synsetId": synset, "name": name, "children": [], "numInstances": count})
    _write(root / "taxonomy.json", json.dumps(taxonomy, indent=2) + "\n")
    return sorted(written)
