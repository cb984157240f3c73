"""The planner: grids and even spreads inside the limits, serpentine order, durations, refusals."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hostd.geometry import Limits, RigGeometry, arc_direction, camera_to_world, rig_angles_for_view, rot_z
from hostd.planner import (
    PlanError,
    direction,
    estimate_seconds,
    even_plan,
    move_time,
    plan_scan,
    rig_angles,
    serpentine,
)


def _angle(a, b):
    da, db = direction(*a), direction(*b)
    return math.degrees(math.acos(max(-1.0, min(1.0, sum(x * y for x, y in zip(da, db))))))


def test_default_grid_uses_30_degree_steps_inside_the_limits_without_repeated_views():
    plan = plan_scan({})
    arcs = sorted({p.arc for p in plan.poses})
    tables = sorted({p.table for p in plan.poses})
    assert arcs == [-90, -60, -30, 0, 30, 60, 90]
    assert tables == [0, 30, 60, 90, 120, 150, 180]
    views = [(p.arc, p.table) for p in plan.poses]
    for i, a in enumerate(views):
        for b in views[i + 1:]:
            assert _angle(a, b) > 1.0, (a, b)
    assert [p.index for p in plan.poses] == list(range(len(plan.poses)))


def test_grid_order_is_serpentine_so_the_table_never_flies_back():
    plan = plan_scan({"arc": [30, 90, 30], "table": [0, 180, 30]})
    rows = [[p.table for p in plan.poses if p.arc == arc] for arc in (30, 60, 90)]
    assert rows[0] == sorted(rows[0])
    assert rows[1] == sorted(rows[1], reverse=True)
    assert rows[2] == sorted(rows[2])
    table_travel = sum(abs(a.table - b.table) for a, b in zip(plan.poses, plan.poses[1:]))
    assert table_travel == 3 * 180


@pytest.mark.parametrize("views", [1, 24, 96, 120])
def test_even_plan_gives_exactly_n_reachable_well_spread_views(views):
    limits = Limits()
    plan = even_plan(views, limits)
    assert len(plan.poses) == views
    for p in plan.poses:
        assert limits.arc_min <= p.arc <= limits.arc_max
        assert limits.table_min <= p.table <= limits.table_max
    if views >= 24:
        pts = [(p.arc, p.table) for p in plan.poses]
        nearest = [min(_angle(a, b) for b in pts if b is not a) for a in pts]
        # Evenly spread: no two views nearly coincide and the gaps are alike.
        assert min(nearest) > 0.5 * (sum(nearest) / len(nearest))


def test_even_plan_fits_a_narrow_table_range():
    limits = Limits(table_min=0, table_max=90)
    plan = even_plan(40, limits)
    assert len(plan.poses) == 40
    assert all(0 <= p.table <= 90 for p in plan.poses)


def test_holdout_views_are_marked_and_apart_from_every_training_view():
    plan = plan_scan({"views": 96, "holdout": 8})
    train = [(p.arc, p.table) for p in plan.poses if not p.holdout]
    held = [(p.arc, p.table) for p in plan.poses if p.holdout]
    assert len(train) == 96 and len(held) == 8
    for h in held:
        assert min(_angle(h, t) for t in train) >= 1.0
    grid = plan_scan({"holdout": 4})
    assert grid.holdout_count == 4


@pytest.mark.parametrize("request_, words", [
    ({"arc": [-120, 90, 30]}, "arc range [-120, 90] outside the rig's limits [-95, 95]"),
    ({"table": [0, 200, 30]}, "table range [0, 200] outside"),
    ({"arc": [30, 10, 5]}, "min is above max"),
    ({"arc": [0, 30, 0]}, "step 0 must be > 0"),
    ({"views": 0}, "views must be at least 1"),
    ({"views": "ten"}, "views must be an integer"),
    ({"views": 10, "arc": [0, 30]}, "not both"),
    ({"holdout": -1}, "holdout -1 outside"),
    ({"arc": "all"}, "arc must be [min, max]"),
])
def test_plans_outside_the_limits_or_malformed_are_refused_with_the_reason(request_, words):
    with pytest.raises(PlanError) as err:
        plan_scan(request_)
    assert words in str(err.value)


def test_move_time_follows_the_trapezoid_and_the_triangle():
    # 90 degrees at 30 deg/s, 60 deg/s^2: 0.5 s ramps each way -> 90/30 + 30/60 = 3.5 s.
    assert move_time(90, 30, 60) == pytest.approx(3.5)
    # 10 degrees never reaches full speed: 2 * sqrt(10 / 60).
    assert move_time(10, 30, 60) == pytest.approx(2 * math.sqrt(10 / 60))


def test_estimate_adds_settle_per_pose_scales_with_time_and_adds_overhead():
    plan = plan_scan({"arc": [0, 60, 30], "table": [0, 0, 30]})
    limits = Limits(settle_time=0.3)
    real = estimate_seconds(plan.poses, limits, start=(0, 0))
    expected = 0.3 + (move_time(30, 30, 60) + 0.3) * 2
    assert real == pytest.approx(expected)
    assert estimate_seconds(plan.poses, limits, (0, 0), time_scale=50) == pytest.approx(expected / 50)
    assert estimate_seconds(plan.poses, limits, (0, 0), per_pose_overhead=0.1) == pytest.approx(expected + 0.3)


def test_serpentine_of_nothing_is_nothing():
    assert serpentine([], 10) == []


@pytest.mark.parametrize("request_, words", [
    ({"arc": [-95, 95, 0.01]}, "19001 arc x 7 table values is 133007 poses; at most 20000"),
    ({"arc": [-95, 95, 1e-12]}, "is 190000000000001 values; at most 20000: use a larger step"),
    ({"table": [0, 180, 1e-9]}, "use a larger step"),
])
def test_a_grid_too_large_is_refused_from_its_size_before_it_is_built(request_, words):
    with pytest.raises(PlanError) as err:
        plan_scan(request_)
    assert words in str(err.value)


def test_the_largest_plans_are_built_with_every_view_apart():
    # Held-out views are kept apart through a grid of cells, not by comparing every pair.
    plan = plan_scan({"views": 2500, "holdout": 2500})
    assert (plan.train_count, plan.holdout_count) == (2500, 2500)
    # All table angles at arc 0 are one view, kept once.
    assert len(plan_scan({"arc": [0, 0], "table": [0, 180, 0.01]}).poses) == 1


@pytest.mark.parametrize("geometry", [RigGeometry(), RigGeometry(arc_radius_mm=450.0, arc_centre_mm=(3.0, -2.0, 20.0))])
def test_the_planners_directions_are_the_rig_models_camera_centres(geometry):
    # One sign convention: the direction the planner spaces views by is where camera_to_world
    # puts the camera, seen from the arc's pivot (turned with the table), for every pose of a plan.
    plan = plan_scan({"views": 60, "holdout": 6})
    grid = plan_scan({"arc": [-90, 90, 30], "table": [0, 180, 30]})
    for pose in plan.poses + grid.poses:
        c2w = camera_to_world(pose.arc, pose.table, geometry)
        pivot = rot_z(-pose.table) @ geometry.arc_centre_m
        centre = (c2w[:3, 3] - pivot) / (geometry.arc_radius_mm / 1000.0)
        assert np.allclose(direction(pose.arc, pose.table), centre, atol=1e-12)
        assert np.allclose(arc_direction(pose.arc, pose.table, geometry), centre, atol=1e-12)
    # ARCHITECTURE.md: positive arc toward the front (-y), the table counter-clockwise seen from
    # above turns the camera clockwise: at arc 90, table 90 the camera sits at -x.
    assert np.allclose(direction(90, 0), (0, -1, 0), atol=1e-12)
    assert np.allclose(direction(90, 90), (-1, 0, 0), atol=1e-12)


def test_the_planners_inverse_is_the_models():
    for polar in (10.0, 45.0, 80.0):
        for azimuth in range(0, 360, 15):
            arc, table = rig_angles(polar, float(azimuth), Limits())
            assert (arc, table) == pytest.approx(rig_angles_for_view(float(azimuth), polar), abs=1e-4)
            d = direction(arc, table)
            assert math.degrees(math.atan2(d[1], d[0])) % 360.0 == pytest.approx(azimuth % 360, abs=1e-3)
