"""pj.models: the procedural generators give the segment count asked for, stay in their
documented bounds, are reproducible from the seed and differ across seeds. numpy only."""

import math
import time

import numpy as np
import pytest

import phantom_jax as pj
from phantom_jax import models

GENERATORS = {
    "straight_hair": models.straight_hair,
    "curly_hair": models.curly_hair,
    "fur_ball": models.fur_ball,
    "yarn": models.yarn,
}
PER_STRAND = {"straight_hair": 16, "curly_hair": 32, "fur_ball": 4, "yarn": 64}


def _non_root(hair):
    mask = np.ones(hair.n_points, bool)
    mask[hair.offsets[:-1]] = False
    return mask


@pytest.mark.parametrize("name", sorted(GENERATORS))
@pytest.mark.parametrize("n", [1000, 1237])
def test_counts_as_asked(name, n):
    hair = GENERATORS[name](n_segments=n, seed=1)
    per = PER_STRAND[name]
    assert hair.n_segments == n
    assert hair.n_strands == math.ceil(n / per)
    assert np.all(hair.segments[:-1] == per) and 1 <= hair.segments[-1] <= per
    assert hair.n_points == n + hair.n_strands
    assert hair.points.dtype == np.float32 and np.all(np.isfinite(hair.points))
    assert hair.thickness is not None and np.all(hair.thickness > 0)
    assert hair.basis == "catmull_rom"
    curves = hair.to_curves()
    assert curves.shape == (n,)
    assert np.all(np.asarray(curves.radii) > 0)
    # points per strand is a knob too
    other = GENERATORS[name](n_segments=n, seed=1, segments_per_strand=5)
    assert other.n_segments == n and other.n_strands == math.ceil(n / 5)


@pytest.mark.parametrize("name", sorted(GENERATORS))
def test_reproducible_from_the_seed_and_seeds_differ(name):
    gen = GENERATORS[name]
    a, b, c = gen(2000, seed=3), gen(2000, seed=3), gen(2000, seed=4)
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.thickness, b.thickness)
    np.testing.assert_array_equal(a.segments, c.segments)
    assert np.mean(np.abs(a.points - c.points)) > 1e-2


@pytest.mark.parametrize("name", ["straight_hair", "curly_hair"])
def test_hair_bounds(name):
    kw = dict(length=0.8, length_jitter=0.25, radius=2e-3, head_radius=1.5, cap_degrees=70.0)
    if name == "curly_hair":
        kw.update(curl_radius=0.05, curl_jitter=0.2)
    hair = GENERATORS[name](3000, seed=5, **kw)
    r = np.linalg.norm(hair.points.astype(np.float64), axis=1)
    roots = hair.points[hair.offsets[:-1]].astype(np.float64)
    np.testing.assert_allclose(np.linalg.norm(roots, axis=1), 1.5, rtol=1e-6)
    polar = np.degrees(np.arccos(np.clip(roots[:, 1] / 1.5, -1, 1)))
    assert polar.max() <= 70.0 + 1e-3 and polar.min() < 20.0  # on the cap, spread over it
    rest = r[_non_root(hair)]
    upper = 1.5 + 2e-3 + 0.8 * 1.25 + (0.05 * 1.2 if name == "curly_hair" else 0.0)
    assert rest.min() >= (1.5 + 2e-3) * (1 - 1e-6)  # outside the head by a root radius
    assert rest.max() <= upper * (1 + 1e-6)
    assert rest.max() > 1.5 + 0.2  # strands do grow away from the head
    # tapered thickness: root radius 2e-3, tip half of it (tip_ratio 0.5)
    np.testing.assert_allclose(hair.thickness[hair.offsets[:-1]], 4e-3, rtol=1e-6)
    np.testing.assert_allclose(hair.thickness[hair.offsets[1:-1] - 1], 2e-3, rtol=1e-6)
    # gravity: tips are lower than roots on average
    tips = hair.points[hair.offsets[1:] - 1]
    assert np.mean(tips[:, 1] - roots[:, 1]) < -0.1


def _turning(hair):
    """Mean angle between consecutive polyline segments within strands."""
    d = np.diff(hair.points.astype(np.float64), axis=0)
    keep = np.ones(len(d), bool)
    keep[hair.offsets[1:-1] - 1] = False  # the step from one strand to the next
    d = d[keep]
    seg_strand = np.repeat(np.arange(hair.n_strands), hair.segments)
    same = seg_strand[1:] == seg_strand[:-1]
    u = d / np.linalg.norm(d, axis=1, keepdims=True)
    cos = np.sum(u[1:] * u[:-1], axis=1)[same]
    return np.degrees(np.arccos(np.clip(cos, -1, 1))).mean()


def test_curly_hair_curls_and_straight_hair_does_not():
    straight = models.straight_hair(3200, seed=0, segments_per_strand=32)
    curly = models.curly_hair(3200, seed=0)
    assert _turning(straight) < 10.0
    assert _turning(curly) > 25.0  # ~45 degrees per step for 8 points per turn
    # the curl winds around the centre line at about curl_radius
    c2 = models.curly_hair(3200, seed=0, curl_radius=1e-9)
    off = np.linalg.norm(curly.points - c2.points, axis=1)[_non_root(curly)]
    assert 0.01 < np.median(off) < 0.04 * 1.3 + 0.01


def test_fur_ball_bounds():
    hair = models.fur_ball(4000, seed=2, ball_radius=2.0, length=0.3, length_jitter=0.3, bend=0.4)
    roots = hair.points[hair.offsets[:-1]].astype(np.float64)
    np.testing.assert_allclose(np.linalg.norm(roots, axis=1), 2.0, rtol=1e-6)
    # roots cover the whole sphere (each octant)
    octant = (roots[:, 0] > 0) * 1 + (roots[:, 1] > 0) * 2 + (roots[:, 2] > 0) * 4
    assert len(np.unique(octant)) == 8
    r = np.linalg.norm(hair.points.astype(np.float64), axis=1)
    assert r.max() <= (2.0 + 0.3 * 1.3 * math.sqrt(1 + 0.4**2)) * (1 + 1e-6)
    tips = hair.points[hair.offsets[1:] - 1].astype(np.float64)
    assert np.mean(np.linalg.norm(tips, axis=1)) > 2.0 + 0.15  # strands point outward


def test_yarn_structure_and_bounds():
    plies, R, L = 3, 0.1, 1.5
    hair = models.yarn(6400, seed=0, plies=plies, yarn_radius=R, length=L, ply_pitch=0.5)
    p = hair.points.astype(np.float64)
    assert np.all(np.abs(p[:, 0]) <= L / 2 * (1 + 1e-6))
    np.testing.assert_allclose(p[hair.offsets[:-1], 0], -L / 2, rtol=1e-6)
    rad = np.hypot(p[:, 1], p[:, 2])
    assert rad.max() <= R * (1 + 1e-6)
    # every fibre stays within its ply: distance to the ply centre line <= ply radius
    sn = math.sin(math.pi / plies)
    Rc, Rp = R / (1 + sn), R / (1 + sn) * sn
    fibre = np.repeat(np.arange(hair.n_strands), hair.segments + 1)
    ply = fibre % plies
    ang = 2 * math.pi * ply / plies + 2 * math.pi * p[:, 0] / 0.5
    d = np.hypot(p[:, 1] - Rc * np.cos(ang), p[:, 2] - Rc * np.sin(ang))
    assert d.max() <= Rp * (1 + 1e-5)
    assert d.mean() > 0.3 * Rp  # fibres fill the ply, not its centre line
    # fibre radius from the packing fraction 0.6 over ceil(100 / 3) fibres per ply
    np.testing.assert_allclose(hair.thickness, 2 * Rp * math.sqrt(0.6 / 34), rtol=1e-6)
    one = models.yarn(640, seed=0, plies=1, yarn_radius=R)
    assert np.hypot(one.points[:, 1], one.points[:, 2]).max() <= R * (1 + 1e-6)


def test_bad_arguments():
    with pytest.raises(ValueError, match="n_segments"):
        models.curly_hair(0)
    with pytest.raises(ValueError, match="segments_per_strand"):
        models.straight_hair(100, segments_per_strand=0)
    with pytest.raises(ValueError, match="radius"):
        models.fur_ball(100, radius=-1.0)
    with pytest.raises(ValueError, match="plies"):
        models.yarn(100, plies=0)
    with pytest.raises(ValueError, match="migration_range"):
        models.yarn(100, migration_range=(0.9, 0.5))


def test_million_segments(capsys):
    """The top of the size knob: exact counts; the time is printed, not asserted (the
    benchmark is `python -m phantom_jax.models`)."""
    for name in ("curly_hair", "yarn"):
        t = time.perf_counter()
        hair = GENERATORS[name](10**6, seed=0)
        dt = time.perf_counter() - t
        assert hair.n_segments == 10**6
        with capsys.disabled():
            print(f"\n{name}(10**6): {dt:.2f} s to generate (under whatever load the test runs)")
    assert pj.models is models
