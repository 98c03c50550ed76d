"""common.geometry: signed distances and outward normals to obstacles and the room's faces,
checked against hand-computed cases and against brute-force sampling of each surface."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common import geometry
from common.scenario import Obstacle, Region, Room

ROOM = Room(lo=(-4.0, -2.0, 0.0), hi=(18.0, 6.0, 7.0))
OPEN_ROOM = Room(lo=(-4.0, -2.0, 0.0), hi=(18.0, 6.0, math.inf))

coord = st.floats(-5.0, 5.0, allow_nan=False)
point = st.tuples(coord, coord, coord)
radius = st.floats(0.05, 3.0)


def _sphere(c, r):
    return Obstacle(shape="sphere", center=tuple(c), radius=r)


def _pillar(c, r):
    return Obstacle(shape="cylinder", center=(c[0], c[1], 0.0), radius=r)


@st.composite
def boxes(draw):
    lo = np.array(draw(point))
    size = np.array(draw(st.tuples(*[st.floats(0.05, 4.0)] * 3)))
    return Obstacle(shape="box", lo=tuple(lo.tolist()), hi=tuple((lo + size).tolist()))


def obstacles():
    return st.one_of(st.builds(_sphere, point, radius), st.builds(_pillar, point, radius), boxes())


def _fibonacci_sphere(m: int) -> np.ndarray:
    k = np.arange(m) + 0.5
    phi = np.arccos(1.0 - 2.0 * k / m)
    theta = math.pi * (1.0 + 5.0 ** 0.5) * k
    return np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], axis=1)


def _surface_samples(ob: Obstacle, p: np.ndarray) -> tuple[np.ndarray, float]:
    """Dense points on the obstacle's surface near ``p`` and the sampling's worst-case gap (the
    largest distance from a surface point to its nearest sample)."""
    if ob.shape == "sphere":
        m = 40_000
        pts = np.array(ob.center) + ob.radius * _fibonacci_sphere(m)
        return pts, ob.radius * 4.0 / math.sqrt(m)
    if ob.shape == "cylinder":
        # the pillar is unbounded in z; its nearest point is at p's height, so a band around it suffices
        ang = np.linspace(0.0, 2 * math.pi, 2000, endpoint=False)
        zs = p[2] + np.linspace(-1.0, 1.0, 201)
        a, z = np.meshgrid(ang, zs, indexing="ij")
        pts = np.stack([ob.center[0] + ob.radius * np.cos(a), ob.center[1] + ob.radius * np.sin(a), z], -1)
        return pts.reshape(-1, 3), math.hypot(ob.radius * math.pi / 2000, 0.005)
    lo, hi = np.array(ob.lo), np.array(ob.hi)
    per = 61
    faces = []
    for axis in range(3):
        others = [a for a in range(3) if a != axis]
        u = np.linspace(lo[others[0]], hi[others[0]], per)
        w = np.linspace(lo[others[1]], hi[others[1]], per)
        uu, ww = np.meshgrid(u, w, indexing="ij")
        for side in (lo[axis], hi[axis]):
            f = np.empty((per * per, 3))
            f[:, axis] = side
            f[:, others[0]] = uu.ravel()
            f[:, others[1]] = ww.ravel()
            faces.append(f)
    step = (hi - lo) / (per - 1)
    return np.concatenate(faces), 0.5 * float(np.linalg.norm(step))


def _on_surface(ob: Obstacle, q: np.ndarray, tol: float = 1e-9) -> bool:
    if ob.shape == "sphere":
        return abs(np.linalg.norm(q - np.array(ob.center)) - ob.radius) <= tol
    if ob.shape == "cylinder":
        return abs(math.hypot(q[0] - ob.center[0], q[1] - ob.center[1]) - ob.radius) <= tol
    lo, hi = np.array(ob.lo), np.array(ob.hi)
    inside_bounds = np.all(q >= lo - tol) and np.all(q <= hi + tol)
    on_a_face = np.any(np.abs(q - lo) <= tol) or np.any(np.abs(q - hi) <= tol)
    return bool(inside_bounds and on_a_face)


def _inside(ob: Obstacle, p: np.ndarray) -> bool:
    if ob.shape == "sphere":
        return np.linalg.norm(p - np.array(ob.center)) < ob.radius
    if ob.shape == "cylinder":
        return math.hypot(p[0] - ob.center[0], p[1] - ob.center[1]) < ob.radius
    return bool(np.all(p > np.array(ob.lo)) and np.all(p < np.array(ob.hi)))


# --------------------------------------------------------------------------- obstacle surfaces


@settings(max_examples=150, deadline=None)
@given(ob=obstacles(), p=point)
def test_surface_distance_normal_and_nearest_point(ob, p):
    p = np.array(p)
    d, n = geometry.surface(p[None, :], ob)
    d, n = float(d[0]), n[0]
    assert np.linalg.norm(n) == pytest.approx(1.0, abs=1e-12)
    q = p - d * n
    assert _on_surface(ob, q, tol=1e-9 * (1 + abs(d)))
    # |d| is the distance to q, the nearest surface point
    assert abs(d) == pytest.approx(float(np.linalg.norm(p - q)), abs=1e-9)
    if abs(d) > 1e-9:
        assert (d < 0) == _inside(ob, p)


@settings(max_examples=25, deadline=None)
@given(ob=obstacles(), p=point)
def test_surface_distance_matches_dense_sampling(ob, p):
    p = np.array(p)
    d = float(geometry.surface(p[None, :], ob)[0][0])
    samples, gap = _surface_samples(ob, p)
    nearest = float(np.min(np.linalg.norm(samples - p, axis=1)))
    # no surface point is closer than |d|, and some sampled point is within the sampling's gap of it
    assert nearest >= abs(d) - 1e-9
    assert nearest <= abs(d) + gap + 1e-9


def test_hand_computed_cases():
    ball = _sphere((1.0, 2.0, 3.0), 0.5)
    d, n = geometry.surface(np.array([[1.0, 2.0, 5.0], [1.0, 2.0, 3.2], [1.0, 2.0, 3.0]]), ball)
    np.testing.assert_allclose(d, [1.5, -0.3, -0.5])
    np.testing.assert_allclose(n, [[0, 0, 1], [0, 0, 1], [1, 0, 0]])  # the centre: a fixed unit normal
    pillar = Obstacle(shape="cylinder", center=(0.0, 0.0, 0.0), radius=1.0)
    d, n = geometry.surface(np.array([[3.0, 4.0, 100.0], [0.0, 0.5, -7.0]]), pillar)
    np.testing.assert_allclose(d, [4.0, -0.5])  # floor to ceiling: z does not matter
    np.testing.assert_allclose(n, [[0.6, 0.8, 0.0], [0.0, 1.0, 0.0]])
    box = Obstacle(shape="box", lo=(0.0, 0.0, 0.0), hi=(2.0, 4.0, 6.0))
    d, n = geometry.surface(np.array([[0.5, 2.0, 3.0], [1.0, 2.0, 5.8], [3.0, 5.0, 7.0], [1.0, -2.0, 3.0]]), box)
    np.testing.assert_allclose(d, [-0.5, -0.2, math.sqrt(3.0), 2.0])
    np.testing.assert_allclose(n, [[-1, 0, 0], [0, 0, 1], np.ones(3) / math.sqrt(3.0), [0, -1, 0]])


def test_obstacle_surface_stacks_every_obstacle():
    obs = (_sphere((0, 0, 0), 1.0), _pillar((5, 0, 0), 0.5), Obstacle(shape="box", lo=(-1, 3, 0), hi=(1, 4, 2)))
    p = np.random.default_rng(7).uniform(-3, 6, size=(30, 3))
    d, n = geometry.obstacle_surface(p, obs)
    assert d.shape == (30, 3) and n.shape == (30, 3, 3)
    for k, ob in enumerate(obs):
        dk, nk = geometry.surface(p, ob)
        np.testing.assert_array_equal(d[:, k], dk)
        np.testing.assert_array_equal(n[:, k], nk)
    np.testing.assert_array_equal(geometry.obstacle_distances(p, obs), d)
    assert geometry.obstacle_surface(p, ())[0].shape == (30, 0)


# --------------------------------------------------------------------------- the room


def test_face_distances_hand_computed():
    p = np.array([[0.0, 1.0, 2.0], [-5.0, 7.0, 8.0]])
    d = geometry.face_distances(p, ROOM)
    np.testing.assert_allclose(d, [[4.0, 18.0, 3.0, 5.0, 2.0, 5.0], [-1.0, 23.0, 9.0, -1.0, 8.0, -1.0]])
    d_open = geometry.face_distances(p, OPEN_ROOM)
    np.testing.assert_array_equal(d_open[:, :5], d[:, :5])
    assert np.all(np.isinf(d_open[:, 5]) & (d_open[:, 5] > 0))  # no ceiling: never near it
    assert geometry.face_distances(np.zeros(3), ROOM).shape == (1, 6)


@settings(max_examples=50, deadline=None)
@given(p=st.tuples(st.floats(-6, 20), st.floats(-4, 8), st.floats(-1, 9)), step=st.floats(0.01, 1.0))
def test_face_normals_point_into_the_room(p, step):
    """Moving along a face's normal moves away from that face by exactly the step; a point is
    inside the room iff every distance is >= 0."""
    p = np.array(p)
    d = geometry.face_distances(p, ROOM)[0]
    for f in range(6):
        moved = geometry.face_distances(p + step * geometry.FACE_NORMALS[f], ROOM)[0]
        assert moved[f] - d[f] == pytest.approx(step, abs=1e-9)
    inside = bool(np.all(p >= np.array(ROOM.lo)) and np.all(p <= np.array(ROOM.hi)))
    assert inside == bool(np.all(d >= 0))
    assert len(geometry.FACE_NAMES) == 6 and not geometry.FACE_NORMALS.flags.writeable


def test_clearance_series_per_step_skips_nan_rows():
    ob = _sphere((0.0, 0.0, 3.0), 0.5)
    p = np.array([
        [[0.0, 0.0, 4.0], [2.0, 0.0, 3.0]],  # obstacle 0.5, 1.5; nearest face: wall y- (2 m)
        [[np.nan, np.nan, np.nan], [0.0, 0.0, 3.2]],  # a UAV down; the other inside the obstacle (-0.3)
        [[np.nan, np.nan, np.nan], [np.nan, np.nan, np.nan]],  # everyone down
    ])
    obs, faces = geometry.clearance_series(p, (ob,), ROOM)
    np.testing.assert_allclose(obs, [0.5, -0.3, np.inf])
    np.testing.assert_allclose(faces, [2.0, 2.0, np.inf])
    no_obs, _ = geometry.clearance_series(p, (), ROOM)
    assert np.all(np.isinf(no_obs))


def test_free_mask_and_free_fraction():
    box = Obstacle(shape="box", lo=(-10.0, -10.0, -10.0), hi=(0.5, 10.0, 10.0))  # covers x < 0.5 of the region
    region = Region(lo=(0.0, 0.0, 2.0), hi=(1.0, 1.0, 2.0))  # a plane: one layer of the grid
    pts = np.array([[0.4, 0.5, 2.0], [0.6, 0.5, 2.0], [0.8, 0.5, 2.0], [0.8, 0.5, 6.9]])
    np.testing.assert_array_equal(geometry.free_mask(pts, obstacles=(box,), room=ROOM, margin=0.2),
                                  [False, False, True, False])  # inside the box; 0.1 from it; 0.3; 0.1 from the ceiling
    assert geometry.free_fraction(region, (), ROOM, 0.5) == 1.0
    x = np.linspace(0.0, 1.0, 24)
    assert geometry.free_fraction(region, (box,), ROOM, 0.0) == pytest.approx(np.mean(x >= 0.5))
    assert geometry.free_fraction(region, (box,), ROOM, 0.25) == pytest.approx(np.mean(x >= 0.75))
    inside = Obstacle(shape="box", lo=(-1.0, -1.0, 1.0), hi=(2.0, 2.0, 3.0))
    assert geometry.free_fraction(region, (inside,), ROOM, 0.0) == 0.0
    # the plane is 2 m above the floor: a 4 m margin leaves nothing free
    assert geometry.free_fraction(region, (), ROOM, 4.0) == 0.0
