"""Test-session setup: float64, a persistent compile cache, and a compile budget.

Compile time dominates this suite on a 2-core CPU, so the number of distinct compiles is
watched: every XLA compile request (`jax.monitoring`'s backend-compile event, which fires
for a real compile and for a persistent-cache hit alike, so the count does not depend on
how warm `.jax_cache` is) is attributed to the test module that caused it. The per-module
counts (and seconds spent compiling or loading from the cache) are printed at the end of
the session, and the session fails when a module exceeds its budget in `COMPILE_BUDGET`
(or `DEFAULT_BUDGET` for a module not listed), or the whole session exceeds `TOTAL_BUDGET`.

Budgets are the count measured when the module was last tuned, plus ~25% headroom (small
eager `jnp` ops compile too, and their number moves a little with the kernels). A new test
module gets `DEFAULT_BUDGET`; when a module legitimately needs more, raise its entry here
and say why in the commit. `PHANTOM_JAX_COMPILE_BUDGET=off` disables the check (the table
is still printed); `=<factor>` scales every budget (e.g. 2 while iterating locally).
`PHANTOM_JAX_COMPILE_LOG=<path>` appends one line per compile request (test id, function
name, seconds, process id, wall-clock time at its end) to find what compiles, and when.
"""

import collections
import gc
import os
import time

# XLA's CPU compiler lowers fusions to LLVM IR by one of two emitters. The default (MLIR-based
# "fusion emitters") costs this suite ~1.9x the compile time of the classic elemental emitters,
# and compile is most of the suite's time: measured 2026-12-18 from a fresh clone (CI=true, two
# workers, quiet 2-core machine) 567 s (845 s compiling) with the default against 343 s (443 s
# compiling) with the classic emitters, all 308 tests passing both ways. Both emitters lower the
# same optimized HLO with IEEE arithmetic, and the tests compare programs with each other and
# with numpy, never with a stored bit pattern from one emitter, so the suite checks the same
# properties either way. (LLVM -O0 would compile faster still, but it changes rounding between
# programs: bit-identity tests failed there, so it is not used.) The tests set the flag in
# every process they start (tests/test_scene.py's two-device subprocess too);
# PHANTOM_JAX_TEST_XLA_DEFAULTS=1 runs the suite with XLA's defaults, as users get them
# (python -m paper_repro --quick in .ci/run always does).
TEST_XLA_FLAGS = "--xla_cpu_use_fusion_emitters=false"
if os.environ.get("PHANTOM_JAX_TEST_XLA_DEFAULTS", "").lower() not in ("1", "true"):
    if TEST_XLA_FLAGS not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {TEST_XLA_FLAGS}".strip()

import jax  # noqa: E402 (after XLA_FLAGS: the CPU backend reads them when it starts)
import pytest  # noqa: E402
from jax import monitoring  # noqa: E402

# float64 must be available for the float64 half of every test; float32 tests pass float32
# arrays explicitly, so enabling x64 changes nothing for them.
jax.config.update("jax_enable_x64", True)

# A persistent compilation cache makes local re-runs fast (modules share compiles through the
# in-process jit caches either way). CI (CI=true) starts from a fresh clone with an empty
# cache, where writing it only costs time, and one fresh-clone run aborted inside jax's
# cache write (compilation_cache.put_executable_and_time, test_scene); so CI runs without
# it unless PHANTOM_JAX_TEST_CACHE names a directory.
_cache = os.environ.get("PHANTOM_JAX_TEST_CACHE")
if _cache is None and os.environ.get("CI", "").lower() not in ("true", "1"):
    _cache = os.path.join(os.path.dirname(__file__), "..", ".jax_cache")
if _cache:
    jax.config.update("jax_compilation_cache_dir", os.path.abspath(_cache))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

# --- compile budget ------------------------------------------------------------------------

# Compile requests per test module. Measured 2026-12-15 (H6), the five modules in one session
# (helpers, api, reliability, agreement, gradients, in that order): api 136, reliability 266
# (179 of them test_kernel_without_jit_matches_batch, eager by design), gradients 83, helpers
# 76, agreement 34. A module run on its own compiles what an earlier module would have
# shared (the 64-pair kernels of tests/_reference.run), so each budget is its count + ~30%
# + the kernels it would share.
# test_exact 25 and test_baselines 28 measured 2026-12-15 (S, cold cache, the two in one
# session, exact first; run on its own test_baselines also compiles the 64-pair exact program
# that test_exact shares with it): budgets 35 and 40. test_warp 114 measured 2026-12-15 (lead,
# after the eager Warp trace became one jitted program per chunk shape; 437 before): 150.
# Measured 2026-12-15 10:30-11:05 (S, CI=true, each module on its own, -n 0), after the
# modules began sharing the 64-pair kernel programs (`_reference.run` and
# `chunk_size=_reference.N`) and test_gradients its one batch program per (method, dtype):
# test_gradients 92, test_scene ~91, test_render 74, test_phantom 64 (25 of them tiny
# host-side compiles of < 0.1 s each), test_agreement 39: + ~25%.
COMPILE_BUDGET = {
    "test_api.py": 190,
    "test_reliability.py": 380,
    "test_gradients.py": 240,  # 190 in the suite (2026-12-21 23:40; eager gradients compile
    # more, smaller programs): + 25%
    "test_helpers.py": 130,  # 90-93 in the suite, 104 on its own (2026-12-21 00:15): + 25%
    "test_agreement.py": 50,
    "test_exact.py": 35,
    "test_baselines.py": 75,  # 60 on its own (2026-12-21, -n 2 with other modules; 36 in the suite): + 25%
    "test_warp.py": 190,  # 2026-12-24: 151 in a worker of its own (+~12: the trace-gradient check)
    # 116 at 2026-12-20 20:30: +9 for test_traversal_compaction_same_answer; 2026-12-24: 94 ->
    # 129 in a suite run with the three trace-gradient tests (eager gradients: the attached
    # derivative, the losses' programs and their transposes)
    "test_scene.py": 160,
    "test_render.py": 68,  # 2026-12-24: 75 -> 48 in the suite (no re-intersection program for
    # gradients), 53 alone with the Curves render gradient
    "test_phantom.py": 80,
}
DEFAULT_BUDGET = 400  # a module not listed above: generous until its owner measures it
# The whole session (all modules, merged over xdist workers): 1364 measured cold (CI=true, two
# workers, 307 tests, 2026-12-15 11:15-11:35 at 7745c94 + the working tree of then; 295 of them
# test_certified's), + 25%; the budget keeps the suite from creeping back up as modules are
# added.
TOTAL_BUDGET = 1700
_BACKEND_COMPILE = "/jax/core/compile/backend_compile_duration"

_counts = collections.Counter()
_seconds = collections.defaultdict(float)
_wall = collections.defaultdict(float)
_current = ["<collection>", "<collection>"]  # module, test id


_log = os.environ.get("PHANTOM_JAX_COMPILE_LOG")  # a path: one line per compile request


def _on_duration(event, duration, **kwargs):
    if event == _BACKEND_COMPILE:
        _counts[_current[0]] += 1
        _seconds[_current[0]] += duration
        if _log:
            with open(_log, "a") as f:
                f.write(f"{_current[1]}\t{kwargs.get('fun_name', '?')}\t{duration:.2f}"
                        f"\t{os.getpid()}\t{time.time():.1f}\n")


monitoring.register_event_duration_secs_listener(_on_duration)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    # setup (module fixtures included), call and teardown count for the item's module
    _current[0], _current[1] = item.path.name, item.nodeid
    t0 = time.perf_counter()
    yield
    _wall[item.path.name] += time.perf_counter() - t0
    _current[0] = _current[1] = "<between tests>"
    if nextitem is None or nextitem.path != item.path:
        _release_executables_if_needed()


# Every compiled executable keeps a few memory mappings of its code. The whole suite compiles
# ~1500 programs in one process; two fresh-clone runs aborted inside XLA (one in a compile, one
# in the compile-cache write) at the same place late in the suite, the kind of failure an
# exhausted vm.max_map_count (65530 by default) gives. So between modules, when the process
# holds more than half that many mappings, the jit caches are cleared (later modules
# recompile what they need; results do not change).
def _map_count():
    try:
        with open("/proc/self/maps") as f:
            return sum(1 for _ in f)
    except OSError:
        return 0


def _map_limit():
    try:
        with open("/proc/sys/vm/max_map_count") as f:
            return int(f.read())
    except (OSError, ValueError):
        return 65530


_maps = {"peak": 0, "clears": 0}


def _release_executables_if_needed():
    n = _map_count()
    _maps["peak"] = max(_maps["peak"], n)
    if n > _map_limit() // 2:
        jax.clear_caches()
        gc.collect()
        _maps["clears"] += 1


def _budget_factor():
    v = os.environ.get("PHANTOM_JAX_COMPILE_BUDGET", "1")
    return None if v.lower() == "off" else float(v)


def _over_budget():
    f = _budget_factor()
    if f is None:
        return []
    over = [(m, n, int(f * COMPILE_BUDGET.get(m, DEFAULT_BUDGET)))
            for m, n in sorted(_counts.items())
            if m.startswith("test_") and n > f * COMPILE_BUDGET.get(m, DEFAULT_BUDGET)]
    total = sum(_counts.values())
    if total > f * TOTAL_BUDGET:
        over.append(("the whole session", total, int(f * TOTAL_BUDGET)))
    return over


# --- pytest-xdist: the suite runs in worker processes (pyproject addopts `-n`) -----------------
# Each worker counts the compiles of the modules it ran (`--dist loadgroup` keeps a module in one
# worker) and hands its tables to the controller, which merges them for the summary and the
# budget check.
#
# Which worker runs what. Jit caches live in one process, so a program that two modules compile
# is compiled once only if both run in the same worker. The modules below all call the default
# 64-pair kernel programs of every method in both dtypes (`_reference.N`: test_api's
# dtype-preservation tests, test_reliability's hostile batches, the golden tubes, ...), which
# `--dist loadfile` compiled in both workers (2026-12-21, `jax_log_compiles`: about 7 of the
# 64-pair `_sharded_batch` programs in each, ~5-12 s each); they run as one xdist group, in one
# worker.
# The modules that compare with the 64-pair float64 exact program (test_gradients' finite
# differences, test_scene's brute force, test_render's depth-loss reference, test_triangles'
# swept-surface check; ~11-14 s of compile each in the suite) are a second group, so that
# program is compiled once there too. The other modules run after these, longest first (module
# wall seconds of a cold run, 2026-12-21 19:59: warp 89, memory 23, helpers 18, io 7,
# models 2), each taken by the worker that finishes first, so the two end close together (the
# two groups ran 405 s and ~450 s of the ~1000 s of module time). A module listed nowhere is
# its own group and runs last.
SHARED_KERNEL_MODULES = ("test_api.py", "test_reliability.py", "test_phantom.py",
                         "test_exact.py", "test_baselines.py", "test_agreement.py",
                         "test_certified.py")
EXACT_REFERENCE_MODULES = ("test_gradients.py", "test_scene.py", "test_render.py",
                           "test_triangles.py")
LONGEST_FIRST = ("test_warp.py", "test_memory.py", "test_helpers.py", "test_io.py",
                 "test_models.py")
_GROUPS = {**{m: "shared_kernels" for m in SHARED_KERNEL_MODULES},
           **{m: "exact_reference" for m in EXACT_REFERENCE_MODULES}}


def _schedule_key(item):
    name = item.path.name
    if name in SHARED_KERNEL_MODULES:
        return (0, 0)
    if name in EXACT_REFERENCE_MODULES:
        return (1, 0)
    return (2, LONGEST_FIRST.index(name) if name in LONGEST_FIRST else len(LONGEST_FIRST))


def pytest_collection_modifyitems(config, items):
    for item in items:
        item.add_marker(pytest.mark.xdist_group(_GROUPS.get(item.path.name, item.path.name)))
    items.sort(key=_schedule_key)  # stable: a module's tests keep their order


def _tables():
    return {"counts": dict(_counts), "seconds": dict(_seconds), "wall": dict(_wall),
            "maps": dict(_maps)}


@pytest.hookimpl(optionalhook=True)
def pytest_testnodedown(node, error):
    out = getattr(node, "workeroutput", {}).get("phantom_jax_compiles")
    if not out:
        return
    _counts.update(out["counts"])
    for m, v in out["seconds"].items():
        _seconds[m] += v
    for m, v in out["wall"].items():
        _wall[m] += v
    _maps["peak"] = max(_maps["peak"], out["maps"]["peak"])
    _maps["clears"] += out["maps"]["clears"]


def _is_worker(config):
    return hasattr(config, "workeroutput")


def pytest_terminal_summary(terminalreporter):
    if _is_worker(terminalreporter.config):
        return
    terminalreporter.write_line(
        f"memory mappings between modules (per process): peak {_maps['peak']} (vm.max_map_count "
        f"{_map_limit()}); jit caches cleared {_maps['clears']} times"
    )
    tr = terminalreporter
    tr.section("compile requests per test module (tests/conftest.py)")
    tr.write_line(f"XLA_FLAGS: {os.environ.get('XLA_FLAGS', '(XLA defaults)')!r}")
    for m in sorted(_counts, key=lambda m: -_counts[m]):
        budget = COMPILE_BUDGET.get(m, DEFAULT_BUDGET) if m.startswith("test_") else "-"
        tr.write_line(f"{m:28s} {_counts[m]:5d} compiles (budget {budget}), "
                      f"{_seconds[m]:7.1f} s compiling, {_wall.get(m, 0.0):7.1f} s wall")
    tr.write_line(f"{'total':28s} {sum(_counts.values()):5d} compiles (budget {TOTAL_BUDGET}), "
                  f"{sum(_seconds.values()):7.1f} s compiling")
    for m, n, b in _over_budget():
        tr.write_line(f"COMPILE BUDGET EXCEEDED: {m} made {n} compile requests, budget {b} "
                      "(tests/conftest.py COMPILE_BUDGET, TOTAL_BUDGET)", red=True)


def pytest_sessionfinish(session, exitstatus):
    if _is_worker(session.config):
        session.config.workeroutput["phantom_jax_compiles"] = _tables()
        return
    if _over_budget() and session.exitstatus == 0:
        session.exitstatus = pytest.ExitCode.TESTS_FAILED
