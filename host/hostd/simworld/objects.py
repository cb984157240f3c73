"""The family of simulated scan objects: the gear and harder objects beside it (thin parts,
concavities, parts occluding parts, fine texture, glossy paint), each a named, seeded set of
closed triangle meshes with a paint per part, standing on the turntable within ~0.1 m of the origin.

Only geometry and materials live here; it never renders, and a name and seed always give the
same object. Seed 0 of every name is its reference member; other seeds vary its proportions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from hostd.simworld import meshes as m
from hostd.simworld.catalogue import OBJECT_NAMES
from hostd.simworld.gear import PALETTES, GearParams, WorldError, gear_mesh

PATTERNS = ("noise", "paint", "print")


@dataclass(frozen=True)
class Material:
    """How a part looks. `pattern`: ``noise`` (colour patches under strong multi-octave noise,
    the gear's machined look), ``paint`` (nearly flat colour with faint noise), ``print`` (fine
    black-on-colour bands of checker, stripes and dots at `cell_mm`). Blinn-Phong highlight of
    `specular` strength and `shininess` exponent (higher: smaller and sharper)."""

    colour_a: tuple[float, float, float]
    colour_b: tuple[float, float, float]
    pattern: str = "noise"
    texture_seed: int = 0
    specular: float = 0.22
    shininess: float = 40.0
    cell_mm: float = 1.0

    def __post_init__(self) -> None:
        if self.pattern not in PATTERNS:
            raise WorldError(f"material pattern {self.pattern!r} must be one of {', '.join(PATTERNS)}")
        if not (0 <= self.specular <= 2 and self.shininess >= 1 and self.cell_mm > 0):
            raise WorldError(f"material needs specular in [0, 2], shininess >= 1, cell_mm > 0; got {self}")


@dataclass(frozen=True, eq=False)
class Part:
    """One closed mesh of an object (vertices in metres) with its material; `smooth` shades it
    with interpolated vertex normals (curved surfaces) instead of flat faces (machined parts)."""

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    material: Material
    smooth: bool = False


@dataclass(frozen=True, eq=False)
class SimObject:
    """A member of the family: `name` and `seed` say which, `params` the drawn dimensions (mm)."""

    name: str
    seed: int
    parts: tuple[Part, ...]
    params: dict = field(default_factory=dict)
    bounds: tuple[list[float], list[float]] | None = None  # None: the parts' own box
    table_radius_mm: float = 110.0
    table_thickness_mm: float = 12.0

    def bounds_m(self) -> tuple[list[float], list[float]]:
        """Axis-aligned box around the object in metres, world frame (a dataset's scene box)."""
        if self.bounds is not None:
            return list(self.bounds[0]), list(self.bounds[1])
        verts = np.concatenate([p.vertices for p in self.parts])
        lo, hi = verts.min(axis=0), verts.max(axis=0)
        return [float(v) for v in lo], [max(0.0, float(v)) for v in hi]

    def to_dict(self) -> dict:
        return {"name": self.name, "seed": self.seed, "params": self.params}


class _Draw:
    """Seed 0 gives each dimension's reference value; other seeds draw it uniformly in a range."""

    def __init__(self, seed: int) -> None:
        self.seed = seed
        self.rng = np.random.default_rng(seed)

    def __call__(self, ref: float, lo: float, hi: float) -> float:
        value = float(self.rng.uniform(lo, hi))  # drawn even for seed 0 so later draws do not shift
        return ref if self.seed == 0 else value

    def integer(self, ref: int, lo: int, hi: int) -> int:
        value = int(self.rng.integers(lo, hi + 1))
        return ref if self.seed == 0 else value

    def palette(self, ref: int) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        k = int(self.rng.integers(len(PALETTES)))
        a, b = PALETTES[ref if self.seed == 0 else k]
        return tuple(a), tuple(b)


def _part(name: str, mesh: m.Mesh, material: Material, smooth: bool = False) -> Part:
    verts, faces = mesh
    return Part(name, verts / 1000.0, faces, material, smooth)


def _gear(seed: int) -> SimObject:
    """The machined spur gear: nearly convex, the family's easy reference."""
    return gear_object(GearParams.from_seed(seed), seed)


def gear_object(p: GearParams, seed: int | None = None) -> SimObject:
    """The gear `p` as an object of the family (`seed` defaults to its texture seed, which
    `GearParams.from_seed` sets to the seed it drew from)."""
    seed = p.texture_seed if seed is None else seed
    paint = Material(p.colour_a, p.colour_b, "noise", p.texture_seed)
    verts, faces = gear_mesh(p)  # already in metres
    return SimObject("gear", seed, (Part("gear", verts, faces, paint),), p.to_dict(), p.bounds_m(),
                     p.table_radius_mm, p.table_thickness_mm)


def _spokes(seed: int) -> SimObject:
    """A spoked wheel standing upright in a fork on a base plate: 2-4 mm spokes with the room
    and the far rim seen between them."""
    d = _Draw(seed)
    radius = d(55.0, 45.0, 60.0)
    spokes = d.integer(8, 5, 12)
    spoke_r = d(1.5, 1.0, 2.0)
    rim_w, rim_t = 8.0, 5.0
    a, b = d.palette(1)  # brass by default: the wheel stands apart from its steel stand
    centre = np.array([0.0, 0.0, 6.0 + radius - 0.5])  # the rim rests on the plate
    upright = m.rotation_x(90.0)  # lathe axis z -> wheel axis along y
    rim = m.transform(m.lathe([(radius - rim_t, -rim_w / 2), (radius, -rim_w / 2), (radius, rim_w / 2),
                               (radius - rim_t, rim_w / 2)], 96), upright, centre)
    hub = m.transform(m.lathe([(1e-3, -8.0), (10.0, -8.0), (10.0, 8.0), (1e-3, 8.0)], 32), upright, centre)
    bars = []
    for k in range(spokes):
        phi = 2 * math.pi * (k + 0.25) / spokes
        u = np.array([math.cos(phi), 0.0, math.sin(phi)])
        bars.append(m.bar(centre + 9.0 * u, centre + (radius - rim_t + 1.0) * u, spoke_r, 10))
    axle = m.bar(centre + [0, -15.0, 0], centre + [0, 15.0, 0], 3.0, 12)
    fork = [m.bar([0.0, y, 5.0], centre + [0, y, 0], 2.5, 10) for y in (-13.0, 13.0)]
    plate = m.box([-35.0, -20.0, 0.0], [35.0, 20.0, 6.0])
    steel = Material(*PALETTES[0], "noise", seed + 11)
    paint = Material(a, b, "noise", seed + 12)
    parts = (_part("wheel", m.merge([rim, hub, *bars]), paint),
             _part("stand", m.merge([axle, *fork, plate]), steel))
    return SimObject("spokes", seed, parts, {"radius_mm": radius, "spokes": spokes, "spoke_diameter_mm": 2 * spoke_r})


def _lattice(seed: int) -> SimObject:
    """A wire-frame cube: square bars 2-4 mm thick on an n x n x n grid of cells, so every view
    looks through several layers of thin bars."""
    d = _Draw(seed)
    side = d(90.0, 70.0, 100.0)
    cells = d.integer(3, 2, 4)
    t = d(3.0, 2.0, 4.0)
    yaw = d(20.0, 0.0, 90.0)
    a, b = d.palette(4)
    grid = [-side / 2 + k * side / cells for k in range(cells + 1)]
    levels = [t / 2 + k * (side - t) / cells for k in range(cells + 1)]
    h = t / 2
    bars = []
    for p in grid:
        for q in grid:  # vertical bars at each (x, y) node
            bars.append(m.box([p - h, q - h, 0.0], [p + h, q + h, side]))
        for z in levels:  # horizontal bars along x and along y at each level
            bars.append(m.box([-side / 2 - h, p - h, z - h], [side / 2 + h, p + h, z + h]))
            bars.append(m.box([p - h, -side / 2 - h, z - h], [p + h, side / 2 + h, z + h]))
    mesh = m.transform(m.merge(bars), m.rotation_z(yaw))
    paint = Material(a, b, "noise", seed + 21)
    return SimObject("lattice", seed, (_part("lattice", mesh, paint),),
                     {"side_mm": side, "cells": cells, "bar_mm": t, "yaw_deg": yaw})


def _chair(seed: int) -> SimObject:
    """A small chair: 4 mm legs, 3 mm stretchers, a back of thin slats under a top rail."""
    d = _Draw(seed)
    w = d(70.0, 60.0, 80.0)
    seat_h = d(48.0, 40.0, 55.0)
    back_h = d(55.0, 45.0, 60.0)
    slats = d.integer(4, 3, 6)
    leg = d(4.0, 3.0, 5.0)
    yaw = d(30.0, 0.0, 360.0)
    a, b = d.palette(2)
    half, inset = w / 2, 3.0
    seat_t = 6.0
    parts = [m.box([-half, -half, seat_h], [half, half, seat_h + seat_t])]
    corners = [(sx * (half - inset - leg / 2), sy * (half - inset - leg / 2)) for sx in (-1, 1) for sy in (-1, 1)]
    top = seat_h + seat_t + back_h
    for x, y in corners:  # rear legs (y > 0) run on up as the back posts
        parts.append(m.box([x - leg / 2, y - leg / 2, 0.0], [x + leg / 2, y + leg / 2, top if y > 0 else seat_h]))
    c = half - inset - leg / 2
    for x in (-c, c):  # side stretchers, front to back, low
        parts.append(m.bar([x, -c, 14.0], [x, c, 14.0], 1.5, 8))
    parts.append(m.bar([-c, 0.0, 20.0], [c, 0.0, 20.0], 1.5, 8))
    rail = 8.0
    parts.append(m.box([-c - leg / 2, c - leg / 2, top - rail], [c + leg / 2, c + leg / 2, top]))
    for k in range(slats):
        x = -c + (k + 1) * 2 * c / (slats + 1)
        parts.append(m.box([x - 1.5, c - 1.25, seat_h + seat_t], [x + 1.5, c + 1.25, top - rail]))
    mesh = m.transform(m.merge(parts), m.rotation_z(yaw))
    paint = Material(a, b, "noise", seed + 31)
    return SimObject("chair", seed, (_part("chair", mesh, paint),),
                     {"width_mm": w, "seat_height_mm": seat_h, "back_height_mm": back_h, "slats": slats,
                      "leg_mm": leg, "yaw_deg": yaw})


def _rim_arc(r_out: float, wall: float, z_top: float, n: int = 9) -> list[tuple[float, float]]:
    """A rounded rim from the outer wall over the top to the inner wall, as (r, z) points."""
    rc, zc, rr = r_out - wall / 2, z_top - wall / 2, wall / 2
    return [(rc + rr * math.cos(a), zc + rr * math.sin(a)) for a in np.linspace(0.0, math.pi, n)]


def _cup(seed: int) -> SimObject:
    """A mug with a handle: a deep concavity seen from above and a hole beside it."""
    d = _Draw(seed)
    r = d(38.0, 30.0, 42.0)
    height = d(85.0, 70.0, 95.0)
    wall = d(3.0, 2.5, 4.0)
    base = 6.0
    a, b = d.palette(3)
    profile = ([(1e-3, 0.0), (r - 2.0, 0.0), (r, 2.0)] + _rim_arc(r, wall, height)
               + [(r - wall, base + 2.0), (r - wall - 2.0, base), (1e-3, base)])
    body = m.lathe(profile, 96)
    s = np.linspace(0.0, math.pi, 40)
    reach, half = d(22.0, 16.0, 26.0), 0.27 * height
    zc = 0.52 * height
    path = np.stack([r - 1.5 + reach * np.sin(s), np.zeros_like(s), zc + half * np.cos(s)], axis=1)
    handle = m.tube(path, 4.0, 16)
    glaze = Material(a, b, "noise", seed + 41, specular=0.35, shininess=60.0)
    parts = (_part("cup", body, glaze, smooth=True), _part("handle", handle, glaze, smooth=True))
    return SimObject("cup", seed, parts, {"radius_mm": r, "height_mm": height, "wall_mm": wall, "handle_mm": reach})


def _bowl(seed: int) -> SimObject:
    """A wide bowl on a foot ring: a shallow concavity whose inside only high views see."""
    d = _Draw(seed)
    r = d(62.0, 50.0, 70.0)
    height = d(45.0, 35.0, 55.0)
    wall = d(3.0, 2.5, 4.0)
    foot_in, foot_out, foot_h = 0.36 * r, 0.45 * r, 5.0
    a, b = d.palette(1)
    outer = [(foot_out + (r - foot_out) * f, foot_h + (height - foot_h) * f ** 1.5) for f in np.linspace(0.0, 1.0, 24)[1:-1]]
    inner_r = r - wall
    inner = [(inner_r * f, foot_h + wall + (height - wall / 2 - foot_h - wall) * f ** 2) for f in np.linspace(1.0, 0.0, 24)[1:-1]]
    profile = ([(1e-3, foot_h), (foot_in, foot_h), (foot_in, 0.0), (foot_out, 0.0), (foot_out, foot_h)]
               + outer + _rim_arc(r, wall, height) + inner + [(1e-3, foot_h + wall)])
    glaze = Material(a, b, "noise", seed + 51, specular=0.3, shininess=50.0)
    return SimObject("bowl", seed, (_part("bowl", m.lathe(profile, 128), glaze, smooth=True),),
                     {"radius_mm": r, "height_mm": height, "wall_mm": wall})


def _assembly(seed: int) -> SimObject:
    """A bracket (base plate and back wall) with a small gear on an axle in front of the wall and
    posts in front of the gear: from the front, three layers occlude one another."""
    d = _Draw(seed)
    posts = d.integer(3, 2, 4)
    post_r = d(5.0, 3.5, 6.0)
    gear_tip = d(30.0, 24.0, 34.0)
    wall_h = d(90.0, 75.0, 100.0)
    plate = m.box([-60.0, -35.0, 0.0], [60.0, 35.0, 6.0])
    wall = m.box([-60.0, 25.0, 6.0], [60.0, 31.0, wall_h])
    gp = GearParams(teeth=18, tip_radius_mm=gear_tip, root_radius_mm=gear_tip - 4.5, bore_radius_mm=6.0,
                    thickness_mm=8.0, chamfer_mm=0.8, keyway_width_mm=0.0, keyway_depth_mm=0.0)
    gz = 6.0 + gear_tip + 4.0
    # gear_mesh's axis is z with its faces at z = 0 and 8: turn it to face -y, 3 mm off the wall.
    verts, faces = gear_mesh(gp)
    gear = m.transform((verts * 1000.0, faces), m.rotation_x(90.0), [-12.0, 22.0, gz])
    axle = m.bar([-12.0, 25.5, gz], [-12.0, 9.0, gz], 5.5, 16)
    xs = np.linspace(-40.0, 38.0, posts)
    post_meshes = [m.lathe([(1e-3, 0.0), (post_r, 0.0), (post_r, 75.0), (post_r - 1.0, 76.0), (1e-3, 76.0)], 32)
                   for _ in xs]
    post_meshes = [m.transform(p, None, [x, -15.0 + 6.0 * (k % 2), 6.0]) for k, (p, x) in enumerate(zip(post_meshes, xs))]
    block = m.box([28.0, -2.0, 6.0], [52.0, 20.0, 40.0])
    anodised = Material(*PALETTES[3], "noise", seed + 61)
    brass = Material(*PALETTES[1], "noise", seed + 62, specular=0.4, shininess=60.0)
    steel = Material(*PALETTES[0], "noise", seed + 63, specular=0.35, shininess=50.0)
    green = Material(*PALETTES[4], "noise", seed + 64)
    parts = (_part("bracket", m.merge([plate, wall]), anodised), _part("gear", m.merge([gear, axle]), brass),
             _part("posts", m.merge(post_meshes), steel, smooth=False), _part("block", block, green))
    return SimObject("assembly", seed, parts, {"posts": posts, "post_radius_mm": post_r, "gear_tip_mm": gear_tip,
                                               "wall_height_mm": wall_h})


def _texture(seed: int) -> SimObject:
    """A printed carton and a printed can: bands of 1 mm checker, stripes and dots, finer than a
    pixel at the training size, over colour patches that still register the views."""
    d = _Draw(seed)
    cell = d(1.0, 0.8, 1.5)
    a, _ = d.palette(5)
    box = m.box([-45.0, -25.0, 0.0], [15.0, 25.0, 90.0])
    can = m.lathe([(1e-3, 0.0), (20.0, 0.0), (20.0, 55.0), (1e-3, 55.0)], 96)
    can = m.transform(can, None, [35.0, -12.0, 0.0])
    ink = Material((0.85, 0.80, 0.55), (0.75, 0.25, 0.20), "print", seed + 71, specular=0.1, shininess=20.0,
                   cell_mm=cell)
    tin = Material((0.55, 0.75, 0.85), a, "print", seed + 72, specular=0.25, shininess=40.0, cell_mm=cell)
    parts = (_part("carton", box, ink), _part("can", can, tin, smooth=True))
    return SimObject("texture", seed, parts, {"cell_mm": cell})


def _glossy(seed: int) -> SimObject:
    """A glossy painted egg-shaped vase with two grooves: its colour is mostly a sharp highlight
    that moves with the view."""
    d = _Draw(seed)
    r = d(42.0, 35.0, 48.0)
    height = d(100.0, 85.0, 110.0)
    shininess = d(120.0, 60.0, 250.0)
    colours = ((0.70, 0.08, 0.06), (0.05, 0.20, 0.60), (0.10, 0.45, 0.15), (0.08, 0.08, 0.09))
    colour = colours[0 if seed == 0 else int(d.rng.integers(len(colours)))]
    half = 0.55 * height
    zc = height - half
    profile = [(1e-3, 0.0)]
    for z in np.linspace(0.0, height, 90)[:-1]:
        e = r * math.sqrt(max(0.0, 1.0 - ((z - zc) / half) ** 2))
        groove = 1.0 - 0.06 * (math.exp(-((z - 0.7 * height) / 3.0) ** 2) + math.exp(-((z - 0.3 * height) / 3.0) ** 2))
        profile.append((max(e * groove, 1e-3), z))
    profile.append((1e-3, height))
    dark = tuple(0.8 * c for c in colour)
    paint = Material(colour, dark, "paint", seed + 81, specular=1.3, shininess=shininess)  # a white peak
    return SimObject("glossy", seed, (_part("vase", m.lathe(profile, 128), paint, smooth=True),),
                     {"radius_mm": r, "height_mm": height, "shininess": shininess, "colour": list(colour)})


_BUILDERS: dict[str, Callable[[int], SimObject]] = {
    "gear": _gear, "spokes": _spokes, "lattice": _lattice, "chair": _chair, "cup": _cup, "bowl": _bowl,
    "assembly": _assembly, "texture": _texture, "glossy": _glossy,
}
if tuple(_BUILDERS) != OBJECT_NAMES:  # a name added to one list only would be listed but not build
    raise ImportError("hostd.simworld: catalogue.OBJECT_INFO and objects._BUILDERS list different objects")


def make_object(name: str = "gear", seed: int = 0) -> SimObject:
    """The member `seed` of the object family `name`; a clear error for an unknown name."""
    if name not in _BUILDERS:
        raise WorldError(f"unknown simulated object {name!r}; choose one of: {', '.join(OBJECT_NAMES)}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise WorldError(f"object seed must be a non-negative integer, got {seed!r}")
    return _BUILDERS[name](seed)
