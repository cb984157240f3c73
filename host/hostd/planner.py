"""Scan planning: which (arc, table) poses to visit, in which order, and how long it will take.

Pure functions of the request and the rig's limits and speeds; it never talks to the rig, and it
never returns a pose outside the limits (an impossible request is refused with the reason).

Three kinds of plan: rings of constant polar angle (what ``arcscan synth`` renders), a grid
from ranges and steps (the research rig used 30-degree increments) and "N views spread evenly over the reachable part of the sphere" (a Fibonacci lattice on the cap the
arc reaches, folded onto the arc's two sides and the turntable's half turn). Held-out views are
placed where no training pose is, for evaluation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

from hostd.errors import HostdError, shown
import numpy as np

from hostd.geometry import (Limits, RigGeometry, arc_direction, camera_to_world, reach, rig_angles_for_view,
                            view_direction)

GOLDEN_ANGLE = math.pi * (3.0 - math.sqrt(5.0))
MAX_VIEWS = 5000
# Every plan is bounded before it is built: at most this many grid points (before duplicates
# are dropped) or lattice points looked at, so no request costs more than about a second.
MAX_GRID_POINTS = 4 * MAX_VIEWS
MAX_LATTICE_POINTS = 20 * MAX_VIEWS
# Two poses closer than this (degrees on the sphere) count as the same view.
SAME_VIEW_DEG = 1.0


class PlanError(HostdError):
    """A scan request that cannot be planned; the message says which value and why."""


@dataclass(frozen=True)
class Pose:
    index: int
    arc: float
    table: float
    holdout: bool = False

    def to_dict(self) -> dict[str, Any]:
        return {"index": self.index, "arc": self.arc, "table": self.table, "holdout": self.holdout}


@dataclass
class Plan:
    poses: list[Pose]
    kind: str  # "grid" | "even"
    request: dict[str, Any] = field(default_factory=dict)

    @property
    def train_count(self) -> int:
        return sum(not p.holdout for p in self.poses)

    @property
    def holdout_count(self) -> int:
        return sum(p.holdout for p in self.poses)


# ---------------------------------------------------------------- requests


def _number(request: Mapping[str, Any], key: str, default: float | None = None) -> float:
    value = request.get(key, default)
    if value is None:
        raise PlanError(f"{key} is missing")
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise PlanError(f"{key} must be a finite number, got {shown(value)}")
    return float(value)


def _count(request: Mapping[str, Any], key: str, default: int = 0) -> int:
    value = request.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int):
        raise PlanError(f"{key} must be an integer, got {shown(value)}")
    if not 0 <= value <= MAX_VIEWS:
        raise PlanError(f"{key} {value} outside [0, {MAX_VIEWS}]")
    return value


def _range(request: Mapping[str, Any], axis: str, lo: float, hi: float, step: float
           ) -> list[float]:
    """Values of one axis from ``{axis}: [min, max, step]`` (or defaults), inside [lo, hi]."""
    spec = request.get(axis)
    if spec is None:
        a, b, s = lo, hi, step
    else:
        if not isinstance(spec, (list, tuple)) or len(spec) not in (2, 3):
            raise PlanError(f"{axis} must be [min, max] or [min, max, step], got {shown(spec)}")
        values = dict(zip(("min", "max", "step"), spec))
        a = _number(values, "min")
        b = _number(values, "max")
        s = _number(values, "step", step)
        if a > b:
            raise PlanError(f"{axis} range [{a:g}, {b:g}]: min is above max")
        if a < lo or b > hi:
            raise PlanError(
                f"{axis} range [{a:g}, {b:g}] outside the rig's limits [{lo:g}, {hi:g}]"
            )
    if s <= 0:
        raise PlanError(f"{axis} step {s:g} must be > 0")
    if spec is None:
        # Defaults: the largest symmetric/anchored grid of this step that fits the limits.
        if axis == "arc" and lo < 0 < hi:
            n = int(math.floor(min(-lo, hi) / s + 1e-9))
            return [k * s for k in range(-n, n + 1)]
        b = a + math.floor((b - a) / s + 1e-9) * s
    count = math.floor((b - a) / s + 1e-9) + 1
    if count > MAX_GRID_POINTS:
        raise PlanError(f"{axis} range [{a:g}, {b:g}] at step {s:g} is {count} values; at most "
                        f"{MAX_GRID_POINTS}: use a larger step")
    return [round(a + k * s, 6) for k in range(count)]


def plan_scan(request: Mapping[str, Any], limits: Limits | None = None,
              arc_step: float = 30.0, table_step: float = 30.0) -> Plan:
    """A plan from a job request: ``views`` (even spread) or ``arc``/``table`` ranges (grid),
    plus optional ``holdout`` views. Raises PlanError naming the offending value."""
    limits = limits or Limits()
    if not isinstance(request, Mapping):
        raise PlanError("scan request must be an object")
    holdout = _count(request, "holdout", 0)
    if "views" in request:
        if "arc" in request or "table" in request:
            raise PlanError("give either views (even spread) or arc/table ranges (grid), not both")
        views = _count(request, "views")
        if views < 1:
            raise PlanError("views must be at least 1")
        return even_plan(views, limits, holdout)
    arcs = _range(request, "arc", limits.arc_min, limits.arc_max, arc_step)
    tables = _range(request, "table", limits.table_min, limits.table_max, table_step)
    if len(arcs) * len(tables) > MAX_GRID_POINTS:
        raise PlanError(f"a grid of {len(arcs)} arc x {len(tables)} table values is "
                        f"{len(arcs) * len(tables)} poses; at most {MAX_GRID_POINTS}: use larger steps")
    return grid_plan(arcs, tables, limits, holdout)


# ---------------------------------------------------------------- sphere <-> rig angles


def direction(arc: float, table: float) -> tuple[float, float, float]:
    """Unit vector from the object to the camera in the object's frame (turntable fixed): the
    rig model's own (`geometry.arc_direction`, the ideal rig), so a plan's spacing is the spacing
    of the poses the dataset records."""
    return arc_direction(arc, table)


def rig_angles(polar_deg: float, azimuth_deg: float, limits: Limits
               ) -> tuple[float, float] | None:
    """The (arc, table) that puts the camera at this direction, or None if unreachable."""
    found = reach(azimuth_deg, polar_deg, limits)
    if found is not None:
        return (round(found[0], 4), round(found[1], 4))
    if polar_deg < 1e-6:
        return (0.0, limits.table_min)
    return None


def _angle_between(a: tuple[float, float, float], b: tuple[float, float, float]) -> float:
    dot = max(-1.0, min(1.0, sum(x * y for x, y in zip(a, b))))
    return math.degrees(math.acos(dot))


class _Directions:
    """Unit vectors in cells of a 3-D grid, so "is any within `degrees` of this one" looks at
    the 27 cells around it instead of every vector: a plan stays linear in its size."""

    def __init__(self, degrees: float) -> None:
        self.degrees = degrees
        self.cell = max(2.0 * math.sin(math.radians(degrees) / 2.0), 1e-9)  # the chord
        self._cells: dict[tuple[int, int, int], list[tuple[float, float, float]]] = {}

    def _key(self, d: tuple[float, float, float]) -> tuple[int, int, int]:
        return (math.floor(d[0] / self.cell), math.floor(d[1] / self.cell), math.floor(d[2] / self.cell))

    def near(self, d: tuple[float, float, float]) -> bool:
        kx, ky, kz = self._key(d)
        return any(_angle_between(d, o) < self.degrees
                   for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)
                   for o in self._cells.get((kx + dx, ky + dy, kz + dz), ()))

    def add(self, d: tuple[float, float, float]) -> None:
        self._cells.setdefault(self._key(d), []).append(d)


def _cap_lattice(count: int, max_polar: float, offset: float) -> list[tuple[float, float]]:
    """``count`` (polar, azimuth) degrees evenly spread on the cap polar <= max_polar."""
    z_min = math.cos(math.radians(max_polar))
    points = []
    for k in range(count):
        z = 1.0 - (k + 0.5) / count * (1.0 - z_min)
        polar = math.degrees(math.acos(max(-1.0, min(1.0, z))))
        # Starting at the back (azimuth 180) keeps the plans hostd made before the planner used
        # the rig model's frame, whose azimuth 0 is the planner's old 180.
        azimuth = (math.degrees((k + offset) * GOLDEN_ANGLE) + 180.0) % 360.0
        points.append((polar, azimuth))
    return points


def _reachable_lattice(want: int, limits: Limits, offset: float) -> list[tuple[float, float]]:
    max_polar = max(abs(limits.arc_min), abs(limits.arc_max))
    if want == 0:
        return []
    # Part of the cap can be out of reach (a table range under a half turn): grow the lattice
    # until exactly `want` of its points are reachable.
    total = want
    for _ in range(64):
        if total > MAX_LATTICE_POINTS:
            break
        kept = [a for a in (rig_angles(p, z, limits) for p, z in _cap_lattice(total, max_polar, offset))
                if a is not None]
        if len(kept) >= want:
            return kept[:want]
        total = max(total + 1, int(total * want / max(len(kept), 1)) + 1)
    raise PlanError(
        f"cannot place {want} views inside the rig's limits "
        f"arc [{limits.arc_min:g}, {limits.arc_max:g}], table [{limits.table_min:g}, {limits.table_max:g}]"
    )


def _holdouts(count: int, train: Sequence[tuple[float, float]], limits: Limits
              ) -> list[tuple[float, float]]:
    """``count`` reachable poses, each at least SAME_VIEW_DEG away from every training pose."""
    if count == 0:
        return []
    out: list[tuple[float, float]] = []
    # An irrational offset of the lattice lands between the training poses of either plan kind.
    for attempt in range(40):
        taken = _Directions(SAME_VIEW_DEG)
        for a, t in train:
            taken.add(direction(a, t))
        out = []
        for arc, table in _reachable_lattice(count + attempt, limits, 0.5 + 0.37 * (attempt + 1)):
            d = direction(arc, table)
            if not taken.near(d):
                out.append((arc, table))
                taken.add(d)
            if len(out) == count:
                return out
    raise PlanError(f"cannot place {count} held-out views apart from the training views")


# ---------------------------------------------------------------- rings (arcscan synth)
# Rings of views over the upper hemisphere and held-out views between the rings, where no ring
# pose is: what `arcscan synth` renders. Pure functions of the view count and the geometry,
# never outside its limits.

MAX_POLAR_DEG = 85.0  # lower rings look at the turntable edge-on and see little of the object
GOLDEN_DEG = 180.0 * (3.0 - math.sqrt(5.0))


def _ring_polars(rings: int, top: float) -> list[float]:
    return [top * (j + 1) / rings for j in range(rings)]


def _top(geometry: RigGeometry) -> float:
    return min(MAX_POLAR_DEG, geometry.limits.arc_max, -geometry.limits.arc_min)


def ring_poses(n_views: int, geometry: RigGeometry | None = None) -> list[tuple[float, float]]:
    """`n_views` (arc, table) pairs on rings of constant polar angle, densest near the horizon.

    About sqrt(n / 2.5) rings share the views in proportion to their circumference (at least 3
    each); each ring's azimuths are evenly spaced and staggered against the ring above.
    """
    g = geometry or RigGeometry()
    if not isinstance(n_views, int) or n_views < 3:
        raise PlanError(f"a scan needs at least 3 views, got {n_views!r}")
    rings = max(1, min(round(math.sqrt(n_views / 2.5)), n_views // 3))
    polars = _ring_polars(rings, _top(g))
    weights = np.array([math.sin(math.radians(p)) for p in polars])
    share = 3 + weights / weights.sum() * (n_views - 3 * rings)
    counts = np.floor(share).astype(int)
    for j in np.argsort(counts - share)[: n_views - counts.sum()]:  # largest remainders get the rest
        counts[j] += 1
    poses = []
    for j, (polar, m) in enumerate(zip(polars, counts)):
        for i in range(m):
            azimuth = 360.0 * (i + 0.5 * (j % 2)) / m
            poses.append(rig_angles_for_view(azimuth, polar, g))
    return poses


def ring_holdouts(k: int, geometry: RigGeometry | None = None, n_grid: int = 24) -> list[tuple[float, float]]:
    """`k` (arc, table) pairs for evaluation, halfway between the rings `ring_poses(n_grid)` uses,
    at golden-angle azimuths, so none coincides with a training view."""
    g = geometry or RigGeometry()
    if not isinstance(k, int) or k < 0:
        raise PlanError(f"holdout count must be a non-negative integer, got {k!r}")
    rings = max(1, min(round(math.sqrt(n_grid / 2.5)), n_grid // 3))
    top = _top(g)
    mids = [top * (j + 0.5) / rings for j in range(rings)]
    return [rig_angles_for_view((17.0 + i * GOLDEN_DEG) % 360.0, mids[i % rings], g) for i in range(k)]


def min_angle_between_views(a: list[tuple[float, float]], b: list[tuple[float, float]],
                            geometry: RigGeometry | None = None) -> float:
    """Smallest angle in degrees between any view direction of `a` and any of `b`."""
    g = geometry or RigGeometry()
    da = np.array([view_direction(camera_to_world(*p, g)) for p in a])
    db = np.array([view_direction(camera_to_world(*p, g)) for p in b])
    return float(np.degrees(np.arccos(np.clip((da @ db.T).max(), -1.0, 1.0))))


# ---------------------------------------------------------------- plans and order


def serpentine(angles: Sequence[tuple[float, float]], band: float) -> list[tuple[float, float]]:
    """Visit order that keeps moves short: rows of similar arc, the table sweeping back and
    forth, so the slow arc moves rarely and the table never flies back a half turn."""
    if not angles:
        return []
    band = max(band, 1e-6)
    rows: dict[int, list[tuple[float, float]]] = {}
    for arc, table in angles:
        rows.setdefault(int(math.floor((arc + 1e-6) / band)), []).append((arc, table))
    ordered: list[tuple[float, float]] = []
    for n, key in enumerate(sorted(rows)):
        row = sorted(rows[key], key=lambda p: (p[1], p[0]), reverse=bool(n % 2))
        ordered.extend(row)
    return ordered


def _number_poses(train: Sequence[tuple[float, float]], holdout: Sequence[tuple[float, float]],
                  band: float) -> list[Pose]:
    # Held-out views are visited in the same serpentine pass, so they cost no extra sweep.
    marked = [(a, t, False) for a, t in train] + [(a, t, True) for a, t in holdout]
    order = serpentine([(a, t) for a, t, _ in marked], band)
    flags = {}
    for a, t, h in marked:
        flags.setdefault((a, t), []).append(h)
    poses = []
    for i, (a, t) in enumerate(order):
        poses.append(Pose(i, a, t, flags[(a, t)].pop(0)))
    return poses


def grid_plan(arcs: Sequence[float], tables: Sequence[float], limits: Limits | None = None,
              holdout: int = 0) -> Plan:
    limits = limits or Limits()
    seen = _Directions(1e-3)
    train: list[tuple[float, float]] = []
    for arc in arcs:
        for table in tables:
            d = direction(arc, table)
            # At arc 0 every table angle is the same view, and (a, 180) is (-a, 0): one is enough.
            if seen.near(d):
                continue
            seen.add(d)
            train.append((arc, table))
    if len(train) + holdout > MAX_VIEWS:
        raise PlanError(f"{len(train) + holdout} views is over the maximum of {MAX_VIEWS}")
    steps = sorted({round(b - a, 6) for a, b in zip(sorted(arcs), sorted(arcs)[1:])})
    band = steps[0] / 2 if steps else 1.0
    held = _holdouts(holdout, train, limits)
    return Plan(_number_poses(train, held, band), "grid",
                {"arc": list(arcs), "table": list(tables), "holdout": holdout})


def even_plan(views: int, limits: Limits | None = None, holdout: int = 0) -> Plan:
    limits = limits or Limits()
    if views + holdout > MAX_VIEWS:
        raise PlanError(f"{views + holdout} views is over the maximum of {MAX_VIEWS}")
    train = _reachable_lattice(views, limits, 0.0)
    held = _holdouts(holdout, train, limits)
    max_polar = max(abs(limits.arc_min), abs(limits.arc_max))
    # Rows about as tall as the lattice spacing, so each row is one table sweep.
    spacing = math.degrees(math.sqrt(2 * math.pi * (1 - math.cos(math.radians(max_polar))) / max(views, 1)))
    return Plan(_number_poses(train, held, max(spacing, 1.0)), "even",
                {"views": views, "holdout": holdout})


# ---------------------------------------------------------------- time


def move_time(distance: float, speed: float, accel: float) -> float:
    """Seconds for a trapezoidal (or triangular) move of ``distance`` degrees."""
    distance = abs(distance)
    if distance == 0:
        return 0.0
    if accel <= 0:
        return distance / speed
    ramp = speed * speed / accel  # distance spent accelerating plus decelerating
    if distance >= ramp:
        return distance / speed + speed / accel
    return 2.0 * math.sqrt(distance / accel)


def pose_time(frm: tuple[float, float], to: tuple[float, float], limits: Limits) -> float:
    """Motion plus settle for one move; both axes move at once, so the slower one counts."""
    arc_t = move_time(to[0] - frm[0], limits.arc_max_speed, limits.arc_accel)
    table_t = abs(to[1] - frm[1]) / limits.table_max_speed if limits.table_max_speed > 0 else 0.0
    return max(arc_t, table_t) + limits.settle_time


def estimate_seconds(poses: Sequence[Pose], limits: Limits | None = None,
                     start: tuple[float, float] = (0.0, 0.0), per_pose_overhead: float = 0.0,
                     time_scale: float = 1.0) -> float:
    """Wall-clock seconds to visit ``poses`` from ``start``: motion and settle in the rig's
    (scaled) time plus hostd's own ``per_pose_overhead`` (capture, write) in real time."""
    limits = limits or Limits()
    total = 0.0
    here = start
    for pose in poses:
        there = (pose.arc, pose.table)
        total += pose_time(here, there, limits) / time_scale + per_pose_overhead
        here = there
    return total
