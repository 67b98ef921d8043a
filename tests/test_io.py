"""pj.io: .hair and Mitsuba curve files (round trips, known bytes, every bad-file error) and
HairModel.to_curves (counts, C1 joins, interpolation, index map). numpy only, except one tiny
pj.intersect check that the converted curves are where the strand is."""

import itertools
import struct

import numpy as np
import pytest

import phantom_jax as pj
from phantom_jax.io import (
    HairModel,
    read_hair,
    read_mitsuba_curves,
    write_hair,
    write_mitsuba_curves,
)


def _model(seed=0, segments=(1, 3, 2, 5), thickness=True, transparency=True, colors=True):
    rng = np.random.default_rng(seed)
    seg = np.asarray(segments)
    P = int(seg.sum()) + seg.size
    return HairModel(
        points=rng.standard_normal((P, 3)).astype(np.float32),
        segments=seg,
        thickness=rng.uniform(0.01, 0.1, P).astype(np.float32) if thickness else None,
        transparency=rng.uniform(0, 1, P).astype(np.float32) if transparency else None,
        colors=rng.uniform(0, 1, (P, 3)).astype(np.float32) if colors else None,
        default_segments=4,
        default_thickness=0.25,
        default_transparency=0.5,
        default_color=(0.1, 0.2, 0.3),
        info="test model",
    )


def _assert_same(a: HairModel, b: HairModel):
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.segments, b.segments)
    for name in ("thickness", "transparency", "colors"):
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            np.testing.assert_array_equal(x, y)
    assert a.info == b.info
    assert a.default_thickness == pytest.approx(b.default_thickness)
    assert a.default_transparency == pytest.approx(b.default_transparency)
    np.testing.assert_allclose(a.default_color, b.default_color, rtol=1e-7)


# -- round trips ---------------------------------------------------------------------------


@pytest.mark.parametrize("th,tr,co", list(itertools.product([False, True], repeat=3)))
def test_round_trip_every_combination_of_optional_arrays(tmp_path, th, tr, co):
    for seg_array, segments in ((None, (1, 3, 2, 5)), (True, (4, 4, 4)), (False, (2, 2)), (None, (4, 4))):
        hair = _model(1, segments, th, tr, co)
        path = tmp_path / "m.hair"
        write_hair(path, hair, segments_array=seg_array)
        back = read_hair(path)
        _assert_same(hair, back)
        bits = struct.unpack_from("<I", path.read_bytes(), 12)[0]
        has_seg = bool(bits & 1)
        # auto: the array is omitted exactly when every strand has default_segments (4)
        expect_seg = seg_array if seg_array is not None else tuple(segments) != (4,) * len(segments)
        assert has_seg == expect_seg
        assert bits == 2 | has_seg | (4 * th) | (8 * tr) | (16 * co)
        assert path.stat().st_size == 128 + 2 * len(segments) * has_seg + hair.n_points * (12 + 4 * th + 4 * tr + 12 * co)
        if not has_seg:
            assert back.default_segments == segments[0]


def test_round_trip_empty_model(tmp_path):
    hair = HairModel(np.zeros((0, 3), np.float32), np.zeros(0, np.int32))
    write_hair(tmp_path / "e.hair", hair)
    back = read_hair(tmp_path / "e.hair")
    assert back.n_strands == 0 and back.n_points == 0


def _tiny_bytes():
    """2 strands (1 and 2 segments), 5 points, segments + points + thickness arrays."""
    pts = [0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 2, 0, 0, 3, 1]
    header = struct.pack(
        "<4sIIIIff3f88s", b"HAIR", 2, 5, 1 | 2 | 4, 7, 0.5, 0.25, 1.0, 0.5, 0.0, b"hand made"
    )
    return header + struct.pack("<2H", 1, 2) + struct.pack("<15f", *pts) + struct.pack("<5f", 0.1, 0.2, 0.3, 0.4, 0.5)


def test_hand_made_file_reads_as_expected(tmp_path):
    data = _tiny_bytes()
    assert len(data) == 128 + 4 + 60 + 20
    path = tmp_path / "tiny.hair"
    path.write_bytes(data)
    hair = read_hair(path)
    np.testing.assert_array_equal(hair.segments, [1, 2])
    np.testing.assert_array_equal(hair.points, np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 2, 0], [0, 3, 1]], np.float32))
    np.testing.assert_array_equal(hair.thickness, np.float32([0.1, 0.2, 0.3, 0.4, 0.5]))
    assert hair.transparency is None and hair.colors is None
    assert hair.default_segments == 7 and hair.default_thickness == 0.5 and hair.default_transparency == 0.25
    assert hair.default_color == (1.0, 0.5, 0.0)
    assert hair.info == "hand made"
    np.testing.assert_array_equal(hair.strand(1), hair.points[2:5])
    np.testing.assert_array_equal(hair.radii(), np.float32([0.05, 0.1, 0.15, 0.2, 0.25]))
    # and it is written back byte for byte
    write_hair(tmp_path / "again.hair", hair)
    assert (tmp_path / "again.hair").read_bytes() == data


def test_default_segments_and_default_thickness(tmp_path):
    header = struct.pack("<4sIIIIff3f88s", b"HAIR", 2, 6, 2, 2, 0.5, 0.0, 1, 1, 1, b"")
    path = tmp_path / "d.hair"
    path.write_bytes(header + np.arange(18, dtype="<f4").tobytes())
    hair = read_hair(path)
    np.testing.assert_array_equal(hair.segments, [2, 2])
    np.testing.assert_array_equal(hair.points.reshape(-1), np.arange(18, dtype=np.float32))
    assert hair.thickness is None
    np.testing.assert_array_equal(hair.radii(), np.full(6, 0.25, np.float32))
    curves = hair.to_curves()
    np.testing.assert_array_equal(np.asarray(curves.radii), np.full((4, 4), 0.25, np.float32))


# -- bad files -----------------------------------------------------------------------------


def _hdr(sig=b"HAIR", H=2, P=5, bits=3, dseg=7, dth=0.5):
    return struct.pack("<4sIIIIff3f88s", sig, H, P, bits, dseg, dth, 0.0, 1, 1, 1, b"")


_SEG = struct.pack("<2H", 1, 2)
_PTS = np.zeros(15, "<f4").tobytes()


def _nan_points(v):
    p = np.zeros(15, "<f4")
    p[7] = v  # point 2, y
    return p.tobytes()


BAD_FILES = {
    "empty file": (b"", "truncated header"),
    "short header": (_hdr()[:100], "truncated header"),
    "bad signature": (_hdr(sig=b"HAIX") + _SEG + _PTS, "bad signature"),
    "reserved bits": (_hdr(bits=3 | 64) + _SEG + _PTS, "reserved bits"),
    "no points array": (_hdr(bits=1) + _SEG, "no points array"),
    "truncated arrays": (_hdr() + _SEG + _PTS[:-4], "truncated"),
    "header counts too large": (_hdr(H=2, P=10**9) + _SEG + _PTS, "truncated"),
    "trailing bytes": (_hdr() + _SEG + _PTS + b"\0\0\0\0", "4 trailing bytes"),
    "missing thickness array": (_hdr(bits=7) + _SEG + _PTS, "truncated"),
    "zero-segment strand": (_hdr(H=2, P=5) + struct.pack("<2H", 0, 3) + _PTS, "strand 0 has zero segments"),
    "segment sum disagrees with point count": (_hdr(H=2, P=5) + struct.pack("<2H", 1, 3) + _PTS, "implies 6 points"),
    "default segments disagree": (_hdr(H=2, P=5, bits=2, dseg=2) + _PTS, "default segment count 2 implies 6"),
    "default segments zero": (_hdr(H=2, P=5, bits=2, dseg=0) + _PTS, "default segment count is 0"),
    "NaN point": (_hdr() + _SEG + _nan_points(np.nan), "position of point 2 is not finite"),
    "Inf point": (_hdr() + _SEG + _nan_points(np.inf), "position of point 2 is not finite"),
    "NaN thickness": (_hdr(bits=7) + _SEG + _PTS + np.float32([0.1, np.nan, 0, 0, 0]).tobytes(), "thickness of point 1 is not finite"),
    "negative thickness": (_hdr(bits=7) + _SEG + _PTS + np.float32([0.1, 0, 0, -1, 0]).tobytes(), "thickness of point 3 is negative"),
    "NaN default thickness": (_hdr(dth=float("nan")) + _SEG + _PTS, "default thickness"),
}


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_bad_file_error_names_the_problem(tmp_path, case):
    data, message = BAD_FILES[case]
    path = tmp_path / "bad.hair"
    path.write_bytes(data)
    with pytest.raises(ValueError, match=message) as info:
        read_hair(path)
    assert "bad.hair" in str(info.value)  # the error names the file


def test_every_truncation_and_header_corruption_is_a_value_error_or_a_valid_model(tmp_path):
    data = _tiny_bytes()
    path = tmp_path / "t.hair"
    for n in range(len(data)):  # every proper prefix is an error, never a partial read
        path.write_bytes(data[:n])
        with pytest.raises(ValueError):
            read_hair(path)
    rng = np.random.default_rng(0)
    n_valid = 0
    for _ in range(300):  # random bytes in the header's counts and defaults
        b = bytearray(data)
        for pos in rng.integers(4, 40, size=rng.integers(1, 4)):
            b[pos] = rng.integers(0, 256)
        path.write_bytes(bytes(b))
        try:
            hair = read_hair(path)
        except ValueError:
            continue
        n_valid += 1
        assert hair.n_points == int(hair.segments.sum()) + hair.n_strands
        assert np.all(np.isfinite(hair.points))
    assert n_valid < 300  # the corruption was detected at least sometimes


def test_write_errors(tmp_path):
    with pytest.raises(ValueError, match="88"):
        write_hair(tmp_path / "x.hair", _model().replace(info="x" * 89))
    with pytest.raises(ValueError, match="same segment count"):
        write_hair(tmp_path / "x.hair", _model(), segments_array=False)
    big = HairModel(np.zeros((70001, 3), np.float32), [70000])
    with pytest.raises(ValueError, match="65535"):
        write_hair(tmp_path / "x.hair", big, segments_array=True)
    with pytest.raises(ValueError, match="HairModel"):
        write_hair(tmp_path / "x.hair", np.zeros((4, 3)))


def test_model_checks_its_counts():
    with pytest.raises(ValueError, match="imply 5 points"):
        HairModel(np.zeros((4, 3)), [1, 2])
    with pytest.raises(ValueError, match="strand 1 has 0 segments"):
        HairModel(np.zeros((3, 3)), [1, 0])
    with pytest.raises(ValueError, match="thickness"):
        HairModel(np.zeros((2, 3)), [1], thickness=np.ones(3))
    with pytest.raises(ValueError, match=r"shape \(P, 3\)"):
        HairModel(np.zeros((2, 2)), [1])


# -- Mitsuba curve files -------------------------------------------------------------------


def test_mitsuba_round_trip_and_layout(tmp_path):
    hair = _model(2, (3, 5, 4), transparency=False, colors=False)
    path = tmp_path / "c.txt"
    write_mitsuba_curves(path, hair)
    lines = path.read_text().split("\n")
    assert lines.count("") == 2 + 1  # two separators and the final newline
    assert len(lines[0].split()) == 4
    back = read_mitsuba_curves(path)
    assert back.basis == "bspline"
    np.testing.assert_array_equal(back.points, hair.points)
    np.testing.assert_array_equal(back.thickness, hair.thickness)
    np.testing.assert_array_equal(back.segments, hair.segments)
    # per-strand arrays, radius column, and the (n - 3)-segment convention of Mitsuba
    strands = [np.concatenate([hair.strand(h), hair.radii()[hair.offsets[h]:hair.offsets[h + 1], None]], 1) for h in range(3)]
    write_mitsuba_curves(tmp_path / "d.txt", strands)
    assert (tmp_path / "d.txt").read_text() == path.read_text()
    curves, (strand, seg) = back.to_curves(return_index=True)
    assert curves.shape == (1 + 3 + 2,)
    for h in range(3):
        ref = pj.Curves.from_bspline(back.strand(h), back.radii()[back.offsets[h]:back.offsets[h + 1]])
        np.testing.assert_allclose(np.asarray(curves.points)[strand == h], np.asarray(ref.points), atol=1e-6)
        np.testing.assert_allclose(np.asarray(curves.radii)[strand == h], np.asarray(ref.radii), atol=1e-6)
        np.testing.assert_array_equal(seg[strand == h], np.arange(hair.segments[h] - 2))


@pytest.mark.parametrize(
    "text,message",
    [
        ("0 0 0 1\n0 0 1 1\n0 0 2\n0 0 3 1\n", "line 3: expected 4 numbers"),
        ("0 0 0 1\n0 0 1 1\n0 x 2 1\n0 0 3 1\n", "line 3: not a number"),
        ("0 0 0 1\n0 0 1 1\n0 nan 2 1\n0 0 3 1\n", "line 3: non-finite"),
        ("0 0 0 1\n0 0 1 -1\n0 0 2 1\n0 0 3 1\n", "line 2: negative radius"),
        ("0 0 0 1\n0 0 1 1\n0 0 2 1\n\n0 0 0 1\n0 0 1 1\n0 0 2 1\n0 0 3 1\n", "before line 4 has 3 control points"),
        ("0 0 0 1\n0 0 1 1\n0 0 2 1\n0 0 3 1\n\n0 0 0 1\n", "last strand has 1 control points"),
        ("\n\n", "no control points"),
    ],
)
def test_mitsuba_bad_lines(tmp_path, text, message):
    path = tmp_path / "bad.txt"
    path.write_text(text)
    with pytest.raises(ValueError, match=message):
        read_mitsuba_curves(path)


def test_mitsuba_comments_and_blank_runs(tmp_path):
    path = tmp_path / "ok.txt"
    path.write_text("# comment\n0 0 0 1\n0 0 1 1\n0 0 2 1\n0 0 3 1\n\n\n\n1 0 0 2\n1 0 1 2\n1 0 2 2\n1 0 3 2\n1 0 4 2\n")
    hair = read_mitsuba_curves(path)
    np.testing.assert_array_equal(hair.segments, [3, 4])
    np.testing.assert_array_equal(hair.thickness, np.float32([2] * 4 + [4] * 5))
    with pytest.raises(ValueError, match="needs >= 4"):
        write_mitsuba_curves(tmp_path / "short.txt", _model())  # the model has a 1-segment strand


# -- to_curves -----------------------------------------------------------------------------


def _joins(curves, strand):
    p = np.asarray(curves.points, np.float64)
    same = strand[1:] == strand[:-1]
    return p[:-1][same], p[1:][same]


@pytest.mark.parametrize("basis", ["catmull_rom", "bspline"])
def test_to_curves_counts_and_c1_joins(basis):
    hair = _model(3, (1, 2, 7, 3, 1))
    curves, (strand, seg) = hair.to_curves(basis=basis, ends="extrapolate", dtype=np.float64, return_index=True)
    assert curves.shape == (hair.n_segments,) and curves.dtype == np.float64
    # the default ends follow the model's own basis (a .hair model): one curve per segment
    assert hair.to_curves(basis=basis).shape == (hair.n_segments,)
    np.testing.assert_array_equal(strand, np.repeat(np.arange(5), hair.segments))
    np.testing.assert_array_equal(seg, np.concatenate([np.arange(k) for k in hair.segments]))
    a, b = _joins(curves, strand)
    assert len(a) == hair.n_segments - hair.n_strands
    np.testing.assert_allclose(a[:, 3], b[:, 0], atol=1e-12)  # C0
    np.testing.assert_allclose(a[:, 3] - a[:, 2], b[:, 1] - b[:, 0], atol=1e-12)  # C1 (same tangent)
    p = np.asarray(curves.points, np.float64)
    o = hair.offsets
    # every strand starts at its root and ends at its tip, for both bases (phantom end points)
    first = np.flatnonzero(seg == 0)
    last = np.r_[first[1:] - 1, len(seg) - 1]
    np.testing.assert_allclose(p[first, 0], hair.points[o[:-1]], atol=1e-6)
    np.testing.assert_allclose(p[last, 3], hair.points[o[1:] - 1], atol=1e-6)
    # end tangent along the first polyline segment
    d = p[first, 1] - p[first, 0]
    e = hair.points[o[:-1] + 1] - hair.points[o[:-1]]
    np.testing.assert_allclose(np.cross(d, e), 0.0, atol=1e-6)
    assert np.all(np.sum(d * e, axis=1) > 0)


def test_catmull_rom_interpolates_points_and_matches_from_catmull_rom():
    hair = _model(4, (4, 6))
    curves, (strand, seg) = hair.to_curves(dtype=np.float64, return_index=True)
    p = np.asarray(curves.points)
    o = hair.offsets
    np.testing.assert_array_equal(p[:, 0], hair.points[o[strand] + seg].astype(np.float64))
    np.testing.assert_array_equal(p[:, 3], hair.points[o[strand] + seg + 1].astype(np.float64))
    r = np.asarray(curves.radii)
    np.testing.assert_allclose(r[:, 0], hair.radii()[o[strand] + seg], rtol=1e-7)
    # the same as the library's strand constructor on the strand padded by reflection
    for h in range(2):
        q = hair.strand(h).astype(np.float64)
        rr = hair.radii()[o[h]:o[h + 1]].astype(np.float64)
        q = np.concatenate([2 * q[:1] - q[1:2], q, 2 * q[-1:] - q[-2:-1]])
        rr = np.concatenate([2 * rr[:1] - rr[1:2], rr, 2 * rr[-1:] - rr[-2:-1]])
        ref = pj.Curves.from_catmull_rom(q, rr)
        np.testing.assert_allclose(p[strand == h], np.asarray(ref.points), atol=1e-12)
        np.testing.assert_allclose(r[strand == h], np.maximum(np.asarray(ref.radii), 0), atol=1e-12)
    # the curve passes through the points at t = 0 and 1 and is C1 in between (a point at t=0.5)
    mid = 0.125 * (p[:, 0] + 3 * p[:, 1] + 3 * p[:, 2] + p[:, 3])
    assert np.all(np.isfinite(mid))


def test_radius_clamped_at_zero_and_inner_ends():
    pts = np.stack([np.arange(5.0), np.zeros(5), np.zeros(5)], 1)
    hair = HairModel(pts, [4], thickness=[2.0, 2.0, 0.0, 0.0, 0.0])
    r = np.asarray(hair.to_curves(dtype=np.float64).radii)
    assert r.min() == 0.0  # Catmull-Rom overshoots below 0 after the drop; clamped
    np.testing.assert_array_equal(r[:, 0], [1, 1, 0, 0])
    inner, (strand, seg) = hair.to_curves(ends="inner", return_index=True)
    assert inner.shape == (2,)
    np.testing.assert_array_equal(seg, [0, 1])
    with pytest.raises(ValueError, match="basis"):
        hair.to_curves(basis="bezier")
    with pytest.raises(ValueError, match="ends"):
        hair.to_curves(ends="clamp")


def test_converted_curves_are_where_the_strand_is():
    # one straight strand along x of radius 0.05; a ray down -z at x = 1.3 hits segment 1
    pts = np.stack([np.arange(4.0), np.zeros(4), np.zeros(4)], 1)
    hair = HairModel(pts, [3], thickness=np.full(4, 0.1))
    curves = hair.to_curves(dtype=np.float64)
    rays = pj.Rays(np.array([[1.3, 0.0, 5.0]]), np.array([[0.0, 0.0, -1.0]]))
    hit = pj.intersect(rays, curves, method="cylinders")  # exact for a straight tube, cheapest compile
    np.testing.assert_array_equal(np.asarray(hit.hit), [False, True, False])
    np.testing.assert_allclose(np.asarray(hit.s)[1], 5.0 - 0.05, atol=1e-9)
    np.testing.assert_allclose(np.asarray(hit.t)[1], 0.3, atol=1e-9)
