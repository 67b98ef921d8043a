"""The memory budget, automatic chunking, the chunk gather and progress reporting.

One kernel shape is compiled for the chunked calls (phantom, float32, chunk 4096) and one for
the unchunked reference (5096 pairs); everything else is host logic or cheap gathers.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import phantom_jax as pj
from phantom_jax import _api, _memory

CHUNK = 4096
DT = np.float32
R, M = 8, 637  # 5096 pairs: one full chunk and an overlapping tail chunk


@pytest.fixture(autouse=True)
def _no_env_limit(monkeypatch):
    monkeypatch.delenv(_memory.ENV_VAR, raising=False)


def _fields(h):
    return {f: np.asarray(getattr(h, f)) for f in h.__dataclass_fields__
            if getattr(h, f) is not None}


def _rays_curves():
    rays, _ = pj.families.make_family("general", R, seed=0, dtype=DT)
    _, curves = pj.families.make_family("general", M, seed=1, dtype=DT)
    return rays, curves


def _limit_for_chunk(method, dtype, n, chunk):
    """A budget under which the planner picks exactly `chunk` (1.5 chunks of room)."""
    fixed, work = _memory.model_constants(method, dtype)
    return fixed + 1.5 * work * chunk + _memory.hit_bytes_per_pair(dtype) * n


# --- the budget -------------------------------------------------------------------------------


def test_budget_reads_memavailable_not_free_pages(tmp_path, monkeypatch):
    meminfo = tmp_path / "meminfo"
    # a machine whose memory is mostly page cache: little free, much available
    meminfo.write_text("MemTotal:       24000000 kB\nMemFree:          100000 kB\n"
                       "MemAvailable:   20000000 kB\nCached:         19000000 kB\n")
    monkeypatch.setattr(_memory, "_MEMINFO", str(meminfo))
    monkeypatch.setattr(_memory, "_CGROUP_V2", (str(tmp_path / "no"), str(tmp_path / "no")))
    monkeypatch.setattr(_memory, "_CGROUP_V1", (str(tmp_path / "no"), str(tmp_path / "no")))
    assert _memory.available_bytes() == 20000000 * 1024
    budget, source = _memory.memory_budget()
    assert budget == _memory._AVAILABLE_FRACTION * 20000000 * 1024
    assert "available" in source
    # a cgroup limit caps it
    (tmp_path / "memory.max").write_text("4294967296\n")
    (tmp_path / "memory.current").write_text("1073741824\n")
    monkeypatch.setattr(_memory, "_CGROUP_V2",
                        (str(tmp_path / "memory.max"), str(tmp_path / "memory.current")))
    assert _memory.available_bytes() == 3 * 2**30
    (tmp_path / "memory.max").write_text("max\n")
    assert _memory.available_bytes() == 20000000 * 1024
    # no meminfo: the sysconf fallback (or None), never a crash
    monkeypatch.setattr(_memory, "_MEMINFO", str(tmp_path / "absent"))
    assert _memory.available_bytes() == _memory._sysconf_available()
    # explicit limits win, in this order
    monkeypatch.setenv(_memory.ENV_VAR, "512MiB")
    assert _memory.memory_budget() == (512 * 2**20, f"${_memory.ENV_VAR}")
    assert _memory.memory_budget(1e9)[0] == 1e9
    assert _memory.parse_bytes("4 GiB") == 4 * 2**30 and _memory.parse_bytes("8e9") == 8e9
    with pytest.raises(ValueError, match="memory size"):
        _memory.parse_bytes("lots")
    with pytest.raises(ValueError, match="positive"):
        _memory.parse_bytes(0)


def test_plan_picks_the_largest_power_of_two_that_fits():
    n = 10**6
    limit = _limit_for_chunk("phantom", DT, n, 5000)  # room for 7500 pairs
    plan = _memory.plan_chunk("phantom", DT, n, memory_limit=limit)
    assert plan.chunk == 4096 and plan.estimate <= limit
    small = _memory.plan_chunk("phantom", DT, 1000, memory_limit="inf")
    assert small.chunk == 1000  # a small batch runs in one piece
    big = _memory.plan_chunk("phantom", DT, n, memory_limit="inf")
    assert big.chunk == _memory.PREFERRED_CHUNK
    # a method the table does not know gets the most conservative constants
    assert _memory.model_constants("unknown", DT) == (
        max(f for f, _ in _memory._MODEL.values()), max(w for _, w in _memory._MODEL.values()))


def test_preferred_chunk_keeps_temporaries_below_glibc_mmap_threshold():
    """`_memory.preferred_chunk`: per device, a chunk whose XLA temporaries stay below the
    size glibc's malloc still reuses after a free (measured: 26.4 MiB reused, 28.9 MiB mapped
    and faulted in afresh on every call; its mmap threshold adapts up to 32 MiB), while the
    next chunk up would not; the methods with small temporaries keep `PREFERRED_CHUNK`.
    Checked on the compiled batch kernels (XLA's memory analysis)."""
    from phantom_jax import families
    from phantom_jax._base import resolve_method
    from phantom_jax._compare import batch_minor_args

    assert _memory.preferred_chunk("phantom", DT) == _memory.PREFERRED_CHUNK
    assert _memory.preferred_chunk("cylinders", DT) < _memory.PREFERRED_CHUNK
    assert _memory.preferred_chunk("exact", np.float64) == _memory.PREFERRED_CHUNK  # measured slower smaller
    # other settings of a method count as its default; `Phantom(certified=True)` is certified
    f64 = np.float64
    assert _memory.preferred_chunk("certified", f64) < _memory.PREFERRED_CHUNK
    assert _memory.preferred_chunk(pj.CertifiedPhantom(first_pass=8), f64) == _memory.preferred_chunk("certified", f64)
    assert _memory.preferred_chunk(pj.Phantom(certified=True), f64) == _memory.preferred_chunk("certified", f64)
    # (certified's chunks are set by measured speed instead: its fixed work per chunk
    # outweighs the page faults, `_memory._PREFERRED_SMALLER`)
    for name in ("cylinders", "phantom"):
        c = _memory.preferred_chunk(name, DT)
        args = batch_minor_args(*families.make_family("general", c, seed=0, dtype=DT))
        temp = jax.jit(resolve_method(name, {}).batch_kernel).lower(*args).compile().memory_analysis()
        reused = 26.5 * 2**20
        assert temp.temp_size_in_bytes < reused, (name, c, temp.temp_size_in_bytes)
        if c < _memory.PREFERRED_CHUNK:  # and the next chunk up would not (why it is smaller)
            assert temp.temp_size_in_bytes * 2 > reused, (name, c, temp.temp_size_in_bytes)


def test_certified_float64_chunk_program_temporaries_are_reused():
    """Certified in float64 runs 32768 pairs per device (`_memory._PREFERRED_SMALLER`, set by
    measured speed): the program `pj.intersect` runs on such a chunk (the input guard
    included, with the package's compile options) keeps its XLA temporaries below the
    size glibc's malloc hands back from call to call. Above it (34.0 MiB until 2026-12-25,
    the compactions' iotas and the fallback's (8 P,) outputs) every call mapped them afresh,
    and the call ran 1.2-1.6x slower (docs/speed.md, session 35); at 26.6 MiB a call
    faults no page in (at 31.2 MiB, 114 pages a call)."""
    from phantom_jax import families

    f64 = np.float64
    c = _memory.preferred_chunk("certified", f64)
    src = _api._Sources.build(*families.make_family("general", c, seed=0, dtype=f64), (c,))
    args = _api._gather(jax.lax.stop_gradient(src), np.int32(0), chunk=c)
    m = pj.CertifiedPhantom()
    program = jax.jit(lambda *a: _api._guarded_chunk(m, *a), compiler_options=pj.compiler_options())
    temp = program.lower(*args).compile().memory_analysis().temp_size_in_bytes
    assert temp < 27 * 2**20, (c, temp / 2**20)


def test_memory_error_only_when_nothing_fits():
    rays = pj.Rays(np.zeros((10**4, 1, 3), DT), np.ones((10**4, 1, 3), DT))
    p = np.asarray([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]], DT)
    curves = pj.Curves(np.broadcast_to(p, (10**4, 4, 3)), np.full((10**4, 4), 0.1, DT))
    # 10^8 pairs: the output alone (5.3 GB in float32) is above 1 GiB
    with pytest.raises(MemoryError, match=r"10{8} pairs.*GiB.*budget 1\.00 GiB.*split the batch"):
        pj.intersect(rays, curves, memory_limit="1GiB")
    # an explicit chunk that cannot fit is refused, not silently shrunk
    fixed, work = _memory.model_constants("phantom", DT)
    limit = fixed + work * 1000 + _memory.hit_bytes_per_pair(DT) * 10**4
    with pytest.raises(MemoryError, match="chunk_size=8192 needs about"):
        pj.intersect(rays[:1], curves, chunk_size=8192, memory_limit=limit)


# --- chunking -------------------------------------------------------------------------------------


def test_forced_limit_runs_what_the_old_guard_refused():
    # The old guard refused when itemsize * (100 n + 1024 n) > limit and asked for chunk_size.
    # Under a limit that leaves room for 1.5 chunks of 4096 pairs, a batch far above the old
    # threshold runs in chunks of 4096, under the modelled budget, and reports its progress.
    fixed, work = _memory.model_constants("phantom", DT)
    hbytes = _memory.hit_bytes_per_pair(DT)
    old_per_pair = np.dtype(DT).itemsize * (100 + 1024)
    n_min = (fixed + 1.5 * work * CHUNK) / (old_per_pair - hbytes)
    rays_n = int(math.ceil(1.2 * n_min / M))  # 20% past the old threshold
    n = rays_n * M
    limit = _limit_for_chunk("phantom", DT, n, CHUNK)
    assert old_per_pair * n > limit  # the old guard raised MemoryError here
    rays, _ = pj.families.make_family("general", rays_n, seed=2, dtype=DT)
    _, curves = _rays_curves()
    seen = []
    h = pj.intersect_pairwise(rays, curves, memory_limit=limit,
                              progress=lambda done, total: seen.append((done, total)))
    assert h.shape == (rays_n, M) and h.s.dtype == DT
    plan = _memory.plan_chunk(pj.Phantom(), DT, n, memory_limit=limit)
    assert plan.chunk == CHUNK and plan.estimate <= limit
    done = [d for d, _ in seen]
    assert all(t == n for _, t in seen) and done[-1] == n
    assert all(b > a for a, b in zip(done, done[1:]))
    assert len(done) == -(-n // CHUNK) and done[0] == CHUNK  # one report per chunk of 4096
    # the first chunk's answers equal those of its 4096 pairs zipped in one batch
    i = np.arange(CHUNK)
    ref = pj.intersect(rays[i // M], curves[i % M])
    got = {f: v.reshape((n,) + v.shape[2:])[:CHUNK] for f, v in _fields(h).items()}
    for f, v in _fields(ref).items():
        np.testing.assert_array_equal(got[f], v, err_msg=f)


def test_chunked_gather_equals_broadcast_unchunked_bit_for_bit():
    rays, curves = _rays_curves()
    chunked = pj.intersect_pairwise(rays, curves, chunk_size=CHUNK)
    # the broadcast path: every pair materialised, zipped, one batch (the old behaviour)
    rb = pj.Rays(*(jnp.broadcast_to(x[:, None], (R, M) + x.shape[1:]).reshape((R * M,) + x.shape[1:])
                   for x in (rays.origins, rays.directions, rays.tmin, rays.tmax)))
    cb = pj.Curves(jnp.broadcast_to(curves.points, (R, M, 4, 3)).reshape(R * M, 4, 3),
                   jnp.broadcast_to(curves.radii, (R, M, 4)).reshape(R * M, 4))
    one = pj.intersect(rb, cb, memory_limit="inf")
    assert int(one.hit.sum()) > 0
    a, b = _fields(chunked), _fields(one)
    for f in b:
        np.testing.assert_array_equal(a[f].reshape(b[f].shape), b[f], err_msg=f)


def test_source_index_matches_numpy_broadcasting():
    batch = (2, 3, 4)
    for shape in [(3, 1), (2, 1, 4), (4,), (1, 1, 1), (2, 3, 4)]:
        padded = (1,) * (len(batch) - len(shape)) + shape
        own = np.arange(math.prod(shape)).reshape(shape)
        want = np.broadcast_to(own, batch).reshape(-1)
        got = _api._source_index(jnp.arange(math.prod(batch), dtype=jnp.int32), batch, padded)
        np.testing.assert_array_equal(np.asarray(got), want, err_msg=str(shape))


def test_traceable_under_jit_with_automatic_chunks():
    rays, curves = _rays_curves()
    n = R * M
    limit = _limit_for_chunk("phantom", DT, n, CHUNK)  # forces 2 chunks inside the jit
    f = jax.jit(lambda r, c: pj.intersect_pairwise(r, c, memory_limit=limit))
    h = f(rays, curves)
    jaxpr = str(jax.make_jaxpr(lambda r, c: pj.intersect_pairwise(
        r, c, memory_limit=limit))(rays, curves))
    assert "scan" in jaxpr or "while" in jaxpr  # a traced loop over chunks
    eager = pj.intersect_pairwise(rays, curves, chunk_size=CHUNK)
    # A different compiled program may round float32 differently (XLA fuses the whole jit):
    # measured on 5000 pairs, at most 1 flag in 5000 and |ds| <= 1e-5 where both hit.
    assert np.mean(np.asarray(h.hit) != np.asarray(eager.hit)) <= 1e-3
    both = np.asarray(h.hit & eager.hit)
    assert both.sum() > 0
    np.testing.assert_allclose(np.asarray(h.s)[both], np.asarray(eager.s)[both], rtol=1e-4)
