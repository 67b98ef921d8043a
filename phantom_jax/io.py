"""Hair models: the `HairModel` container, Cem Yuksel's `.hair` files and Mitsuba curve files.

A hair model is a set of strands, each a polyline of control points from root to tip, stored
"strand after strand" in one `(P, 3)` array with a per-strand segment count (a strand with
`k` segments has `k + 1` points), as in Cem Yuksel's `.hair` format. `HairModel.to_curves`
turns it into the `pj.Curves` of cubic Bezier tube segments every intersector takes.

**Formats.**

- `.hair` (Cem Yuksel, http://www.cemyuksel.com/research/hairmodels/): a 128-byte
  little-endian header

      bytes  0..3    "HAIR"
      bytes  4..7    uint32 number of strands H
      bytes  8..11   uint32 number of points P
      bytes 12..15   uint32 bit field of the arrays present: 1 segments, 2 points,
                     4 thickness, 8 transparency, 16 colours (bits 5..31 reserved, 0)
      bytes 16..19   uint32 default segments per strand (used when there is no segments array)
      bytes 20..23   float32 default thickness
      bytes 24..27   float32 default transparency
      bytes 28..39   float32[3] default colour
      bytes 40..127  char[88] information string (NUL padded)

  then the arrays present, in this order: segments `uint16[H]`, points `float32[P*3]`,
  thickness `float32[P]`, transparency `float32[P]`, colours `float32[P*3]`.
  The reader is strict: the file length must equal exactly what the header announces, and
  every inconsistency raises a `ValueError` that names it (see `read_hair`).

- Mitsuba curve text (the `bsplinecurve` / `linearcurve` shapes of Mitsuba 3): one control
  point per line, `x y z r` (`r` the radius), a blank line between strands. The points are
  uniform cubic B-spline control points: a strand of `n >= 4` points gives `n - 3` segments
  in Mitsuba (the Embree convention), so a model read from such a file has
  `basis="bspline"` and, by default, `to_curves` reproduces exactly those `n - 3` segments.

Choices where the formats are silent are listed in `docs/models.md`.
"""

from __future__ import annotations

import dataclasses
import math
import os
import struct
from typing import Optional, Sequence, Union

import numpy as np

from ._types import _BSPLINE_TO_BEZIER, _CATMULL_ROM_TO_BEZIER, Curves

__all__ = [
    "HairModel",
    "read_hair",
    "write_hair",
    "read_mitsuba_curves",
    "write_mitsuba_curves",
]

_HEADER = struct.Struct("<4sIIIIff3f88s")  # 128 bytes
assert _HEADER.size == 128

_BIT_SEGMENTS = 1
_BIT_POINTS = 2
_BIT_THICKNESS = 4
_BIT_TRANSPARENCY = 8
_BIT_COLORS = 16
_KNOWN_BITS = 31

_BASES = {"catmull_rom": _CATMULL_ROM_TO_BEZIER, "bspline": _BSPLINE_TO_BEZIER}
_ENDS = ("extrapolate", "inner")


def _opt_array(x, shape_tail, name, n):
    if x is None:
        return None
    a = np.ascontiguousarray(np.asarray(x, dtype=np.float32))
    want = (n,) + shape_tail
    if a.shape != want:
        raise ValueError(f"HairModel: {name} must have shape {want}, got {a.shape}")
    return a


@dataclasses.dataclass(frozen=True, eq=False)
class HairModel:
    """A hair model: strands of control points, root to tip, strand after strand.

    **Arguments / fields:**

    - `points`: float32 `(P, 3)`, all strands' points one strand after the other.
    - `segments`: int32 `(H,)`, segments per strand; strand `h` has `segments[h] + 1` points,
      so `P == sum(segments + 1)`. Every strand has at least one segment.
    - `thickness`: float32 `(P,)` per-point diameter, or `None` (then `default_thickness`).
    - `transparency`: float32 `(P,)` or `None`.
    - `colors`: float32 `(P, 3)` or `None`.
    - `default_segments`, `default_thickness`, `default_transparency`, `default_color`,
      `info`: the `.hair` header fields (defaults used where an array is absent).
    - `basis`: how the points define the centre line, `"catmull_rom"` (the strand passes
      through its points; `.hair` files and the generators) or `"bspline"` (uniform cubic
      B-spline control points; Mitsuba curve files). The default of `to_curves`.

    The constructor checks shapes and counts and raises `ValueError` naming what disagrees;
    arrays are converted to float32 / int32 (copies are not shared with the caller's arrays
    unless they already have that dtype and layout).
    """

    points: np.ndarray
    segments: np.ndarray
    thickness: Optional[np.ndarray] = None
    transparency: Optional[np.ndarray] = None
    colors: Optional[np.ndarray] = None
    default_segments: int = 0
    default_thickness: float = 1.0
    default_transparency: float = 0.0
    default_color: tuple = (1.0, 1.0, 1.0)
    info: str = ""
    basis: str = "catmull_rom"

    def __post_init__(self):
        pts = np.ascontiguousarray(np.asarray(self.points, dtype=np.float32))
        if pts.size == 0:
            pts = pts.reshape(0, 3)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"HairModel: points must have shape (P, 3), got {pts.shape}")
        seg = np.asarray(self.segments)
        if seg.ndim != 1:
            raise ValueError(f"HairModel: segments must have shape (H,), got {seg.shape}")
        if seg.size and not np.issubdtype(seg.dtype, np.integer):
            if not np.all(seg == np.round(seg)):
                raise ValueError("HairModel: segments must be integers")
        seg = seg.astype(np.int64)
        if seg.size and seg.min() < 1:
            h = int(np.argmin(seg))
            raise ValueError(f"HairModel: strand {h} has {seg[h]} segments (needs >= 1)")
        n_pts = int(seg.sum()) + seg.size
        if n_pts != pts.shape[0]:
            raise ValueError(
                f"HairModel: segments imply {n_pts} points (sum of segments + 1 per strand) "
                f"but points has {pts.shape[0]}"
            )
        if self.basis not in _BASES:
            raise ValueError(
                f"HairModel: basis must be one of {sorted(_BASES)}, got {self.basis!r}"
            )
        P = pts.shape[0]
        set_ = object.__setattr__
        set_(self, "points", pts)
        set_(self, "segments", seg.astype(np.int32))
        set_(self, "thickness", _opt_array(self.thickness, (), "thickness", P))
        set_(self, "transparency", _opt_array(self.transparency, (), "transparency", P))
        set_(self, "colors", _opt_array(self.colors, (3,), "colors", P))
        color = tuple(float(c) for c in np.asarray(self.default_color, np.float64).reshape(-1))
        if len(color) != 3:
            raise ValueError(f"HairModel: default_color must have 3 entries, got {len(color)}")
        set_(self, "default_color", color)
        set_(self, "default_segments", int(self.default_segments))
        set_(self, "default_thickness", float(self.default_thickness))
        set_(self, "default_transparency", float(self.default_transparency))
        set_(self, "info", str(self.info))

    def __repr__(self) -> str:
        arrays = [n for n in ("thickness", "transparency", "colors") if getattr(self, n) is not None]
        lo, hi = self.bounds() if self.n_points else (None, None)
        return (
            f"HairModel({self.n_strands} strands, {self.n_points} points, {self.n_segments} "
            f"segments, basis={self.basis!r}, arrays={arrays}, bounds={lo}..{hi}, "
            f"info={self.info!r})"
        )

    # -- sizes and per-strand views -------------------------------------------------------

    @property
    def n_strands(self) -> int:
        return int(self.segments.shape[0])

    @property
    def n_points(self) -> int:
        return int(self.points.shape[0])

    @property
    def n_segments(self) -> int:
        """Total number of polyline segments, `sum(segments)`."""
        return int(self.segments.sum(dtype=np.int64))

    @property
    def offsets(self) -> np.ndarray:
        """int64 `(H + 1,)`: strand `h` is `points[offsets[h]:offsets[h + 1]]`."""
        out = np.zeros(self.n_strands + 1, np.int64)
        np.cumsum(self.segments.astype(np.int64) + 1, out=out[1:])
        return out

    def strand(self, h: int) -> np.ndarray:
        """The `(segments[h] + 1, 3)` points of strand `h`."""
        o = self.offsets
        return self.points[o[h] : o[h + 1]]

    def radii(self) -> np.ndarray:
        """float32 `(P,)` per-point radius: `thickness / 2`, or `default_thickness / 2`."""
        if self.thickness is not None:
            return self.thickness * np.float32(0.5)
        return np.full(self.n_points, 0.5 * self.default_thickness, np.float32)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounds `(lo (3,), hi (3,))` of the points (not padded by the radius)."""
        return self.points.min(axis=0), self.points.max(axis=0)

    def replace(self, **changes) -> "HairModel":
        """A copy with some fields replaced (`dataclasses.replace`)."""
        return dataclasses.replace(self, **changes)

    # -- conversion to Bezier tube segments -----------------------------------------------

    def curve_index(self, ends: Optional[str] = None) -> tuple[np.ndarray, np.ndarray]:
        """For each curve of `to_curves(ends=ends)`: `(strand (M,), segment (M,))`, int32.

        `segment` counts from the root: with `ends="extrapolate"` curve `(h, i)` runs from
        point `i` to point `i + 1` of strand `h`; with `ends="inner"` it is spanned by
        control points `i .. i + 3`.
        """
        ends = self._ends(ends)
        strand, seg, _ = self._windows(ends)
        return strand.astype(np.int32), seg.astype(np.int32)

    def to_curves(
        self,
        basis: Optional[str] = None,
        ends: Optional[str] = None,
        dtype=np.float32,
        return_index: bool = False,
    ):
        """The strands as cubic Bezier tube segments (radius = thickness / 2).

        **Arguments:**

        - `basis`: `"catmull_rom"` (the centre line passes through every point, $C^1$ joins,
          tangent $(p_{i+1} - p_{i-1})/2$ at point $i$) or `"bspline"` (uniform cubic
          B-spline, $C^2$ joins, approximating). Default: `self.basis`.
        - `ends`: how a strand's ends are treated.
            - `"extrapolate"` (the default unless the model's own basis is `"bspline"`): a
              phantom point is added at each end by reflection, $p_{-1} = 2p_0 - p_1$ and
              $p_n = 2p_{n-1} - p_{n-2}$, so a strand of $n$ points gives $n - 1$ curves, one
              per polyline segment (curve $i$ from $p_i$ to $p_{i+1}$ for Catmull-Rom), with
              end tangent $p_1 - p_0$. With `"bspline"` the same padding makes the strand
              start exactly at $p_0$ and end exactly at $p_{n-1}$ (the B-spline of
              $(2p_0 - p_1, p_0, p_1)$ at its knot is $p_0$).
            - `"inner"` (the default for a model whose own `basis` is `"bspline"`, i.e. read
              from a Mitsuba file, whichever `basis` is asked for here): no padding; a strand
              of $n$ points gives $n - 3$ curves, segment $i$ spanned by points $i .. i + 3$
              (the Mitsuba / Embree convention and that of `pj.Curves.from_bspline` /
              `from_catmull_rom`). Strands with fewer than 4 points give no curve.
        - `dtype`: float dtype of the result (the conversion is done in float64).
        - `return_index`: also return `(strand (M,), segment (M,))` as `curve_index` does.

        **Returns:** `pj.Curves` of shape `(M,)`, strands in file order and segments root to
        tip; `M = n_segments` for `ends="extrapolate"`. The radius uses the same basis as the
        centre line; its Bezier coefficients are clamped at 0 (a Catmull-Rom or B-spline
        radius can overshoot below 0 next to an abrupt drop in thickness; `pj.intersect`
        would report a negative coefficient as `RESULTS.negative_radius`).
        """
        basis = self.basis if basis is None else basis
        if basis not in _BASES:
            raise ValueError(f"to_curves: basis must be one of {sorted(_BASES)}, got {basis!r}")
        ends = self._ends(ends)
        strand, seg, win = self._windows(ends)
        pts = self.points.astype(np.float64)
        rad = self.radii().astype(np.float64)
        if ends == "extrapolate":
            pts = _pad_reflected(pts, self.offsets, self.segments)
            rad = _pad_reflected(rad, self.offsets, self.segments)
        m = _BASES[basis]
        bez_p = np.matmul(m, pts[win]).astype(dtype)  # (4, 4) @ (M, 4, 3)
        bez_r = np.maximum(np.matmul(rad[win], m.T), 0.0).astype(dtype)  # (M, 4) @ (4, 4)
        curves = Curves(bez_p, bez_r)
        if return_index:
            return curves, (strand.astype(np.int32), seg.astype(np.int32))
        return curves

    def _ends(self, ends):
        # the default follows where the points came from (self.basis), not the basis asked
        # for, so switching the basis of a .hair model keeps one curve per segment
        if ends is None:
            ends = "inner" if self.basis == "bspline" else "extrapolate"
        if ends not in _ENDS:
            raise ValueError(f"ends must be one of {_ENDS}, got {ends!r}")
        return ends

    def _windows(self, ends):
        """Curve -> (strand, segment, (M, 4) point indices); for "extrapolate" the indices are
        into the padded array of `_pad_reflected`, for "inner" into `points`."""
        seg = self.segments.astype(np.int64)
        H = seg.size
        if ends == "extrapolate":
            count = seg
        else:
            count = np.maximum(seg + 1 - 3, 0)
        M = int(count.sum())
        strand = np.repeat(np.arange(H, dtype=np.int64), count)
        first = np.zeros(H, np.int64)
        if H > 1:
            np.cumsum(count[:-1], out=first[1:])
        local = np.arange(M, dtype=np.int64) - first[strand]
        start = self.offsets[:-1]
        if ends == "extrapolate":
            start = start + 2 * np.arange(H, dtype=np.int64)
        win = (start[strand] + local)[:, None] + np.arange(4)[None, :]
        return strand, local, win


def _pad_reflected(a, offsets, segments):
    """Insert a reflected phantom value before and after every strand: strand h's n values
    become (2 a_0 - a_1, a_0, ..., a_{n-1}, 2 a_{n-1} - a_{n-2}) and start at offsets[h] + 2h."""
    H = segments.size
    P = a.shape[0]
    strand_of_point = np.repeat(np.arange(H, dtype=np.int64), segments.astype(np.int64) + 1)
    out = np.empty((P + 2 * H,) + a.shape[1:], a.dtype)
    out[np.arange(P, dtype=np.int64) + 2 * strand_of_point + 1] = a
    first, last = offsets[:-1], offsets[1:] - 1
    h2 = 2 * np.arange(H, dtype=np.int64)
    out[first + h2] = 2.0 * a[first] - a[first + 1]
    out[last + h2 + 2] = 2.0 * a[last] - a[last - 1]
    return out


# -- .hair files --------------------------------------------------------------------------


def _fail(path, msg):
    raise ValueError(f"{os.fspath(path)}: {msg}")


def _check_finite(path, name, a, width):
    bad = ~np.isfinite(a)
    if bad.any():
        i = int(np.flatnonzero(bad.reshape(-1))[0]) // width
        _fail(path, f"{name} of point {i} is not finite (NaN or Inf)")


def read_hair(path) -> HairModel:
    """Read a Cem Yuksel `.hair` file.

    **Arguments:**

    - `path`: a file path (str or `os.PathLike`).

    **Returns:** a `HairModel` with `basis="catmull_rom"`; `segments` is filled from the
    default segment count when the file has no segments array; `thickness`, `transparency`
    and `colors` are `None` when absent (their header defaults are kept on the model).

    **Raises:** `ValueError` naming the file and what is wrong: a file shorter than the
    128-byte header, a signature other than `HAIR`, reserved bits set in the array field, no
    points array, no segments array with a default segment count of 0, a file length that
    disagrees with the header's counts (too short or with trailing bytes), a strand with zero
    segments, a segment total that disagrees with the point count, or non-finite points,
    thickness, transparency or colours, or a negative thickness. Nothing is returned for a
    file with any of these problems.
    """
    with open(path, "rb") as f:
        data = f.read()
    if len(data) < _HEADER.size:
        _fail(path, f"truncated header: the file has {len(data)} bytes, a .hair header has 128")
    (sig, H, P, bits, dseg, dthick, dtrans, c0, c1, c2, info_b) = _HEADER.unpack_from(data, 0)
    if sig != b"HAIR":
        _fail(path, f"bad signature {sig!r}: a .hair file starts with b'HAIR'")
    if bits & ~_KNOWN_BITS:
        _fail(path, f"array bit field {bits:#x} sets reserved bits {bits & ~_KNOWN_BITS:#x}")
    if not bits & _BIT_POINTS:
        _fail(path, "the array bit field has no points array (bit 2); the file holds no geometry")
    has_seg = bool(bits & _BIT_SEGMENTS)
    if not has_seg and H > 0 and dseg == 0:
        _fail(path, "no segments array and the default segment count is 0 (zero-segment strands)")
    sizes = [  # (name, present, bytes)
        ("segments", has_seg, 2 * H),
        ("points", True, 12 * P),
        ("thickness", bool(bits & _BIT_THICKNESS), 4 * P),
        ("transparency", bool(bits & _BIT_TRANSPARENCY), 4 * P),
        ("colors", bool(bits & _BIT_COLORS), 12 * P),
    ]
    sizes = [(n, s) for n, here, s in sizes if here]
    expected = _HEADER.size + sum(s for _, s in sizes)
    present = ", ".join(n for n, _ in sizes)
    if len(data) < expected:
        _fail(
            path,
            f"file is truncated: the header announces {H} strands and {P} points with arrays "
            f"[{present}], {expected} bytes in all, but the file has {len(data)} bytes",
        )
    if len(data) > expected:
        _fail(
            path,
            f"{len(data) - expected} trailing bytes: the header announces {H} strands and {P} "
            f"points with arrays [{present}], {expected} bytes in all, but the file has "
            f"{len(data)} bytes",
        )
    pos = _HEADER.size
    arrays = {}
    for name, size in sizes:
        if name == "segments":
            arrays[name] = np.frombuffer(data, "<u2", H, pos).astype(np.int64)
        else:
            width = 3 if name in ("points", "colors") else 1
            a = np.frombuffer(data, "<f4", P * width, pos).astype(np.float32)
            arrays[name] = a.reshape(P, 3) if width == 3 else a
        pos += size
    if has_seg:
        seg = arrays["segments"]
        if seg.size and seg.min() == 0:
            h = int(np.flatnonzero(seg == 0)[0])
            _fail(path, f"strand {h} has zero segments (every strand needs at least one)")
    else:
        seg = np.full(H, dseg, np.int64)
    implied = int(seg.astype(np.int64).sum()) + H
    if implied != P:
        src = "the segments array" if has_seg else f"the default segment count {dseg}"
        _fail(
            path,
            f"{src} implies {implied} points (segments + 1 per strand, {H} strands) but the "
            f"header says {P} points",
        )
    _check_finite(path, "position", arrays["points"], 3)
    for name, width in (("thickness", 1), ("transparency", 1), ("colors", 3)):
        if name in arrays:
            _check_finite(path, name, arrays[name], width)
    if "thickness" in arrays and arrays["thickness"].size and arrays["thickness"].min() < 0:
        i = int(np.flatnonzero(arrays["thickness"] < 0)[0])
        _fail(path, f"thickness of point {i} is negative")
    if "thickness" not in arrays and not (math.isfinite(dthick) and dthick >= 0):
        _fail(
            path,
            f"no thickness array and the default thickness {dthick} is not a finite value >= 0",
        )
    info = info_b.split(b"\0", 1)[0].decode("utf-8", errors="replace")
    return HairModel(
        points=arrays["points"],
        segments=seg,
        thickness=arrays.get("thickness"),
        transparency=arrays.get("transparency"),
        colors=arrays.get("colors"),
        default_segments=dseg,
        default_thickness=dthick,
        default_transparency=dtrans,
        default_color=(c0, c1, c2),
        info=info,
        basis="catmull_rom",
    )


def write_hair(path, hair: HairModel, segments_array: Optional[bool] = None) -> None:
    """Write a `HairModel` as a Cem Yuksel `.hair` file that `read_hair` reads back equal.

    **Arguments:**

    - `path`: file path.
    - `hair`: the model. Its points and optional arrays are written as float32.
    - `segments_array`: write the segments array (bit 1)? `None` (default): omit it exactly
      when every strand has `hair.default_segments` segments (the file then relies on the
      header default, as `read_hair` fills it back); `True`: always write it; `False`: never
      (every strand must then have the same count, which becomes the header default).

    **Raises:** `ValueError` if a strand has more than 65535 segments (the format stores
    `uint16`), if `segments_array=False` with unequal strands, or if `info` is longer than
    88 bytes in UTF-8.
    """
    if not isinstance(hair, HairModel):
        raise ValueError(f"write_hair: hair must be a HairModel, got {type(hair).__name__}")
    seg = hair.segments
    H, P = hair.n_strands, hair.n_points
    dseg = hair.default_segments
    uniform = H == 0 or bool(np.all(seg == seg[0]))
    if segments_array is None:
        segments_array = not (uniform and (H == 0 or int(seg[0]) == dseg))
    if not segments_array:
        if not uniform:
            raise ValueError(
                "write_hair: segments_array=False needs every strand to have the same segment count"
            )
        if H:
            dseg = int(seg[0])
    if segments_array and H and int(seg.max()) > 0xFFFF:
        raise ValueError(
            f"write_hair: a strand has {int(seg.max())} segments; .hair stores at most 65535"
        )
    if not 0 <= dseg <= 0xFFFFFFFF:
        raise ValueError(f"write_hair: default_segments {dseg} does not fit a uint32")
    info = hair.info.encode("utf-8")
    if len(info) > 88:
        raise ValueError(f"write_hair: info is {len(info)} bytes in UTF-8; the header holds 88")
    bits = _BIT_POINTS
    bits |= _BIT_SEGMENTS if segments_array else 0
    bits |= _BIT_THICKNESS if hair.thickness is not None else 0
    bits |= _BIT_TRANSPARENCY if hair.transparency is not None else 0
    bits |= _BIT_COLORS if hair.colors is not None else 0
    header = _HEADER.pack(
        b"HAIR", H, P, bits, dseg,
        hair.default_thickness, hair.default_transparency, *hair.default_color,
        info.ljust(88, b"\0"),
    )
    parts = [header]
    if segments_array:
        parts.append(seg.astype("<u2").tobytes())
    parts.append(hair.points.astype("<f4").tobytes())
    for a in (hair.thickness, hair.transparency, hair.colors):
        if a is not None:
            parts.append(a.astype("<f4").tobytes())
    with open(path, "wb") as f:
        f.write(b"".join(parts))


# -- Mitsuba curve text files -------------------------------------------------------------


def read_mitsuba_curves(path) -> HairModel:
    """Read a Mitsuba 3 curve file (`x y z r` per line, a blank line between strands).

    **Returns:** a `HairModel` with `basis="bspline"`, `thickness = 2 r` and
    `segments = n - 1` for a strand of `n` control points (the `.hair` meaning: points minus
    one; `to_curves()` then gives the `n - 3` B-spline segments Mitsuba renders). Lines that
    start with `#` are taken as comments (an extension: Mitsuba itself has none). Several
    blank lines count as one separator.

    **Raises:** `ValueError` with the line number for a line that is not four numbers, a
    non-finite coordinate or radius, a negative radius, a strand with fewer than 4 control
    points (Mitsuba rejects those too), or a file with no control points.
    """
    rows: list[list[float]] = []
    counts: list[int] = []
    current = 0
    with open(path, "r", encoding="utf-8", errors="replace") as f:
        for lineno, line in enumerate(f, 1):
            s = line.strip()
            if s.startswith("#"):
                continue
            if not s:
                if current:
                    if current < 4:
                        _fail(path, f"strand ending before line {lineno} has {current} control "
                                    "points; a cubic B-spline strand needs at least 4")
                    counts.append(current)
                    current = 0
                continue
            tok = s.split()
            if len(tok) != 4:
                _fail(
                    path,
                    f"line {lineno}: expected 4 numbers 'x y z r', got {len(tok)} fields: "
                    f"{s[:80]!r}",
                )
            try:
                v = [float(t) for t in tok]
            except ValueError:
                _fail(path, f"line {lineno}: not a number in {s[:80]!r}")
            if not all(math.isfinite(x) for x in v):
                _fail(path, f"line {lineno}: non-finite value in {s[:80]!r}")
            if v[3] < 0:
                _fail(path, f"line {lineno}: negative radius {v[3]}")
            rows.append(v)
            current += 1
    if current:
        if current < 4:
            _fail(path, f"the last strand has {current} control points; a cubic B-spline strand "
                        "needs at least 4")
        counts.append(current)
    if not rows:
        _fail(path, "no control points in the file")
    a = np.asarray(rows, np.float64)
    return HairModel(
        points=a[:, :3].astype(np.float32),
        segments=np.asarray(counts, np.int32) - 1,
        thickness=(2.0 * a[:, 3].astype(np.float32)).astype(np.float32),
        basis="bspline",
    )


def write_mitsuba_curves(
    path, hair: Union[HairModel, Sequence[np.ndarray]], radius: Optional[float] = None
) -> None:
    """Write strands as a Mitsuba 3 curve file that `read_mitsuba_curves` reads back equal.

    **Arguments:**

    - `path`: file path.
    - `hair`: a `HairModel` (radius = thickness / 2, or default_thickness / 2), or a sequence
      of per-strand arrays of shape `(n, 4)` (`x y z r`) or `(n, 3)` (then `radius` is used).
    - `radius`: overrides the radius of every point.

    Values are written as float32 with 9 significant digits, so they read back bit-equal.
    The points are written as they are: a Catmull-Rom model (a `.hair` file, a generator)
    becomes B-spline control points, a smoother curve that no longer passes through them.
    Mitsuba needs at least 4 points per strand; shorter strands raise `ValueError`.
    """
    if isinstance(hair, HairModel):
        r = hair.radii() if radius is None else np.full(hair.n_points, radius, np.float32)
        allp = np.concatenate([hair.points, r[:, None]], axis=1).astype(np.float32)
        o = hair.offsets
        strands = [allp[o[h] : o[h + 1]] for h in range(hair.n_strands)]
    else:
        strands = []
        for k, s in enumerate(hair):
            s = np.asarray(s, np.float32)
            if s.ndim != 2 or s.shape[1] not in (3, 4):
                raise ValueError(
                    f"write_mitsuba_curves: strand {k} must have shape (n, 4) or (n, 3), "
                    f"got {s.shape}"
                )
            if s.shape[1] == 3 or radius is not None:
                if radius is None:
                    raise ValueError(
                        f"write_mitsuba_curves: strand {k} has no radius column and radius is None"
                    )
                s = np.concatenate([s[:, :3], np.full((s.shape[0], 1), radius, np.float32)], axis=1)
            strands.append(s)
    for k, s in enumerate(strands):
        if s.shape[0] < 4:
            raise ValueError(
                f"write_mitsuba_curves: strand {k} has {s.shape[0]} points; Mitsuba needs >= 4"
            )
        if not np.all(np.isfinite(s)):
            raise ValueError(f"write_mitsuba_curves: strand {k} has a non-finite value")
    with open(path, "w", encoding="utf-8") as f:
        for k, s in enumerate(strands):
            if k:
                f.write("\n")
            np.savetxt(f, s, fmt="%.9g")
