"""`python -m paper_repro [--quick] [--only name,name] [--jobs N] [--no-readme] [--readme-only]`:
run every experiment (or rewrite the README's generated part from the last
figures/numbers.json).

Discovers experiments/*.py that are not private (no leading underscore), not benchmarks
(bench_*.py: run those on their own) and define
`main(quick: bool) -> dict`, runs them in `--jobs` processes (default 2, or 1 on a one-core
machine): the scripts of ORDER in one process, so each method compiles once for all of
them (see experiments/_style.run), the others spread over the other processes by their
last run's CPU time (compiling is single-threaded; two processes on two cores take about
half the wall time). It collects their numbers into figures/numbers.json and rewrites the
part of paper_repro/README.md between the GENERATED markers. A script that raises is
reported and the others still run; the exit status is then 1.
"""

from __future__ import annotations

import argparse
import importlib.util
import inspect
import json
import math
import os
import pathlib
import re
import sys
import time
import traceback

ROOT = pathlib.Path(__file__).resolve().parent.parent
EXPERIMENTS = ROOT / "experiments"
FIGURES = ROOT / "figures"
README = pathlib.Path(__file__).resolve().parent / "README.md"
BEGIN = "<!-- BEGIN GENERATED: written by `python -m paper_repro`; edit the scripts, not this part -->"
END = "<!-- END GENERATED -->"

# run these first, in this order (the cheap illustrations first); any other script after,
# alphabetically
ORDER = ("dt_curves", "iterations_illustrated", "curve_images", "convergence_counts",
         "failure_cases", "accuracy_vs_thickness", "speed_table")


def discover():
    """`(name, path)` of the public experiment scripts, in running order."""
    # bench_*.py are benchmarks with their own command lines, not figures of the paper
    paths = {p.stem: p for p in sorted(EXPERIMENTS.glob("*.py"))
             if not p.name.startswith("_") and not p.name.startswith("bench_")}
    names = [n for n in ORDER if n in paths] + sorted(n for n in paths if n not in ORDER)
    # `def main(quick...`: scripts with another entry point (say `main(argv)`) are not ours
    # to call; they are skipped without being imported
    sig = re.compile(r"^def main\(\s*quick\b", re.M)
    return [(n, paths[n]) for n in names if sig.search(paths[n].read_text())]


def load(name, path):
    if str(EXPERIMENTS) not in sys.path:
        sys.path.insert(0, str(EXPERIMENTS))
    mod = sys.modules.get(name)
    if mod is not None and getattr(mod, "__file__", None) == str(path):
        return mod
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod  # scripts import each other by name (dt_curves, curve_images)
    spec.loader.exec_module(mod)
    return mod


def jsonable(x):
    """numpy scalars / arrays, tuples, non-finite floats -> plain JSON values."""
    try:
        import numpy as np
    except ImportError:  # pragma: no cover
        np = None
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if np is not None and isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if np is not None and isinstance(x, np.generic):
        return jsonable(x.item())
    if isinstance(x, float) and not math.isfinite(x):
        return str(x)
    if isinstance(x, (str, int, float, bool)) or x is None:
        return x
    return str(x)


def _mtimes():
    return {p: p.stat().st_mtime_ns for p in FIGURES.glob("*") if p.is_file()} if FIGURES.exists() else {}


def _saved():
    """Paths written by `_style.save` in this process so far."""
    mod = sys.modules.get("_style")
    return getattr(mod, "SAVED", []) if mod is not None else []


def _figures_of(name, before, n_saved, exclusive):
    """The files a script wrote: those `_style.save` wrote while it ran, and the files of
    figures/ that changed meanwhile, where no other process writes there (`exclusive`), else
    only those named after the script (speed_table.md)."""
    saved = {pathlib.Path(p).name for p in _saved()[n_saved:]}
    changed = {p.name for p, m in _mtimes().items() if before.get(p) != m and p.name != "numbers.json"}
    mine = saved | {f for f in changed if exclusive or f.startswith(name)}
    return sorted(f"figures/{f}" for f in mine)


def run_all(quick: bool, only=None, exclusive=True):
    import jax

    jax.config.update("jax_enable_x64", True)
    scripts = discover()
    if only:
        scripts = [s for s in scripts if s[0] in only]
    results = {}
    t_all = time.perf_counter()
    from phantom_jax._compare import device_string

    device = device_string()
    print(f"paper_repro: {len(scripts)} experiments, quick={quick}, device {device}", flush=True)
    for k, (name, path) in enumerate(scripts):
        print(f"[{k + 1}/{len(scripts)}] {name} ...", flush=True)
        t0 = time.perf_counter()
        before = _mtimes()  # a figure is the script's if it was written (changed) while it ran
        n_saved = len(_saved())
        entry = {"script": f"experiments/{path.name}"}
        c0 = time.process_time()
        try:
            mod = load(name, path)
            if not callable(getattr(mod, "main", None)):
                print("  skipped: no main()", flush=True)
                continue
            need = [p for p in inspect.signature(mod.main).parameters.values()
                    if p.name != "quick" and p.default is p.empty
                    and p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)]
            if need:  # `main(quick, method)`: not callable as main(quick=...)
                print(f"  skipped: main() needs {', '.join(p.name for p in need)} besides quick", flush=True)
                results[name] = dict(entry, ok=True, skipped=f"main() needs {', '.join(p.name for p in need)}",
                                     title=name, seconds=0.0, cpu_seconds=0.0, figures=[])
                continue
            entry["numbers"] = jsonable(mod.main(quick=quick) or {})
            entry["ok"] = True
            doc = (mod.__doc__ or "").strip().splitlines()
            entry["title"] = doc[0] if doc else name
        except Exception:  # one broken script must not stop the others
            traceback.print_exc()
            entry["ok"] = False
            entry["error"] = traceback.format_exc(limit=3)
        entry["seconds"] = round(time.perf_counter() - t0, 1)
        entry["cpu_seconds"] = round(time.process_time() - c0, 1)
        entry["figures"] = _figures_of(name, before, n_saved, exclusive)
        results[name] = entry
        print(f"[{k + 1}/{len(scripts)}] {name} done in {entry['seconds']:.0f} s wall, {entry['cpu_seconds']:.0f} s CPU "
              f"({'ok' if entry['ok'] else 'FAILED'}); {time.perf_counter() - t_all:.0f} s so far", flush=True)
    total = time.perf_counter() - t_all
    return results, total, device


def _cpu():
    """user + sys seconds of this process and of its finished children."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def _shares_kernels(name):
    """Scripts of ORDER and any that intersect through `_style.run` / `_style.timed` share
    compiled kernels (one chunk shape per method and dtype)."""
    if name in ORDER:
        return True
    path = EXPERIMENTS / f"{name}.py"
    return path.exists() and re.search(r"\bstyle\.(run|timed|run_one)\(", path.read_text()) is not None


def plan(names, jobs, last):
    """Split the scripts over `jobs` processes. The scripts that share compiled kernels
    (`_shares_kernels`) stay in one process; the others go, longest first, to the least
    loaded process, by their CPU seconds on the last run (`last`)."""
    groups = [[n for n in names if _shares_kernels(n)]] + [[] for _ in range(jobs - 1)]
    load = [sum(last.get(n, 30.0) for n in groups[0])] + [0.0] * (jobs - 1)
    for n in sorted((n for n in names if n not in groups[0]), key=lambda n: -last.get(n, 30.0)):
        k = min(range(jobs), key=lambda j: load[j])
        groups[k].append(n)
        load[k] += last.get(n, 30.0)
    order = {n: i for i, n in enumerate(names)}
    return [sorted(g, key=order.get) for g in groups if g]


def run_parallel(quick, only, jobs):
    """`run_all` in `jobs` worker processes (compilation is single-threaded, so on a
    2-core machine two processes take about half the wall time); results merged in the
    running order."""
    import subprocess
    import tempfile
    import threading

    names = [n for n, _ in discover() if not only or n in only]
    last = {}
    path = FIGURES / "numbers.json"
    if path.exists():
        try:
            last = {k: float(v.get("cpu_seconds", v.get("seconds", 30.0)))
                    for k, v in json.loads(path.read_text()).get("scripts", {}).items()}
        except (ValueError, AttributeError):
            last = {}
    groups = plan(names, jobs, last)
    print(f"paper_repro: {len(names)} experiments in {len(groups)} processes: "
          + "; ".join(",".join(g) for g in groups), flush=True)
    t0 = time.perf_counter()
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="paper_repro_"))
    procs = []
    for k, g in enumerate(groups):
        out = tmp / f"worker{k}.json"
        cmd = [sys.executable, "-m", "paper_repro", "--worker", str(out), "--only", ",".join(g)]
        cmd += ["--quick"] if quick else []
        p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1)

        def pump(p=p, k=k):
            for line in p.stdout:
                print(f"<{k}> {line}", end="", flush=True)

        th = threading.Thread(target=pump, daemon=True)
        th.start()
        procs.append((p, th, out, g))
    results, device = {}, "?"
    for p, th, out, g in procs:
        rc = p.wait()
        th.join()
        if out.exists():
            doc = json.loads(out.read_text())
            results.update(doc["results"])
            device = doc["device"]
        for n in g:
            if n not in results:
                results[n] = {"script": f"experiments/{n}.py", "ok": False, "title": n, "seconds": 0.0,
                              "figures": [], "error": f"worker process exited with {rc}"}
    total = time.perf_counter() - t0
    order = {n: i for i, n in enumerate(names)}
    return dict(sorted(results.items(), key=lambda kv: order.get(kv[0], 1e9))), total, device


# --- the generated part of README.md -------------------------------------------------------


def _get(doc, script, *keys):
    x = doc["scripts"].get(script, {}).get("numbers")
    for k in keys:
        if not isinstance(x, dict) or k not in x:
            return None
        x = x[k]
    return x


def _pct(x):
    return "n/a" if x is None else f"{100 * float(x):.2f}%"


def _f(x, fmt="{:.2f}"):
    return "n/a" if x is None else fmt.format(float(x))


def _claims(doc):
    """Rows `(claim, source, paper, ours, script)`; ours read from the run's numbers."""
    rows = []
    r32 = lambda k: _get(doc, "speed_table", "float32", "ratios", k)
    r64 = lambda k: _get(doc, "speed_table", "float64", "ratios", k)
    for k, paper, src in (("phantom / cpa", "1.25x", "talk: phantom 25% faster than Budan (CPA) on CPU"),
                          ("cylinders / phantom", "1.05x", "talk: fixed cylinders about 5% faster"),
                          ("cpa / linearized", "5x", "talk: Budan 5x faster than adaptive linearization")):
        ours = ", ".join(f"{_f(r(k))}x ({name})" for r, name in ((r32, "float32"), (r64, "float64"))
                         if r(k) is not None) or "n/a"
        rows.append((f"speed {k}", src, paper, ours, "speed_table"))
    w = _get(doc, "convergence_counts", "worst_hit_iterations")
    where = _get(doc, "convergence_counts", "worst_hit_where")
    mean = _get(doc, "convergence_counts", "phantom", "hit_mean")
    rows.append(("worst-case iterations", "paper Sec. 4: worst model needed 36", "36",
                 f"{w} per hit ({where}; counts both starts and endpoint evaluations, cap 40 per start); "
                 f"mean {_f(mean, '{:.1f}')} per hit on 'general'", "convergence_counts"))
    ab = _get(doc, "convergence_counts", "ablations_bent") or {}
    if ab:
        txt = "; ".join(f"{k}: mean {_f(v.get('mean'), '{:.1f}')}, max {v.get('max')}, misses {_pct(v.get('missed_exact_hits'))} of exact hits"
                        for k, v in ab.items())
        rows.append(("regula falsi + bisection every 4th step, clamp 0.5", "paper Sec. 4 / talk", "(design choice)", txt, "convergence_counts"))
    acc = _get(doc, "accuracy_vs_thickness", "vs_thickness", "phantom")
    th = _get(doc, "accuracy_vs_thickness", "thickness")
    if acc and th:
        rows.append(("phantom stop tolerance |dt| < 5e-5", "paper Sec. 4", "5e-5 in t",
                     "|ds|/r p99 vs exact: " + ", ".join(f"{_f(a['ds_p99'], '{:.1e}')} at r/L={t:g}" for a, t in zip(acc, th)),
                     "accuracy_vs_thickness"))
    cpa = _get(doc, "accuracy_vs_thickness", "vs_thickness", "cpa")
    lin = _get(doc, "accuracy_vs_thickness", "vs_thickness", "linearized")
    if cpa and lin:
        rows.append(("CPA more accurate than adaptive linearization", "Reshetov 2017 abstract: 1000x", "1000x",
                     "p99 |ds|/r linearized / CPA: " + ", ".join(
                         f"{(l['ds_p99'] / c['ds_p99']) if c['ds_p99'] else float('nan'):.2g}x at r/L={t:g}" for c, l, t in zip(cpa, lin, th))
                     + " (CPA reports the centre line's depth, so against the swept surface it is off by ~r)",
                     "accuracy_vs_thickness"))
    ex = _get(doc, "failure_cases", "cpa_failure_example")
    if ex:
        rows.append(("CPA failure", "talk: CPA root t=0.2 at 1.4 r, ray enters at t=0.92", "t=0.2, 1.4 r, entry 0.92",
                     f"CPA root t={_f(ex['cpa_t'])} at {_f(ex['cpa_distance_over_r'])} r (miss), exact entry t={_f(ex['exact_t'])}, "
                     f"phantom {'hits' if ex['phantom_hit'] else 'misses'}", "failure_cases"))
    cr = _get(doc, "failure_cases", "cpa_rates_general")
    if cr:
        rows.append(("CPA is not the swept-volume intersection", "talk", "(qualitative)",
                     f"on 'general': false hits {_pct(cr['false_hit'])}, false misses {_pct(cr['false_miss'])} of pairs", "failure_cases"))
    hr = _get(doc, "failure_cases", "hidden_root_missed_exact_hits")
    if hr:
        rows.append(("hidden root; pre-splitting into 8 cures it", "paper Sec. 5, talk", "(qualitative; paper splits 8)",
                     "; ".join(f"{fam}: " + ", ".join(f"{k} misses {_pct(v)}" for k, v in d.items()) for fam, d in hr.items())
                     + " of exact hits", "failure_cases"))
    er = _get(doc, "failure_cases", "end_radii")
    if er:
        rows.append(("very different end radii fail", "paper Sec. 5 ('impossible curves')", "(qualitative)",
                     "phantom disagreement with exact at r ratio " + ", ".join(
                         f"{r}: {_pct(v)}" for r, v in zip(er["ratios"], er["disagreement"]["phantom"])), "failure_cases"))
    gr = _get(doc, "failure_cases", "grazing_disagreement")
    if gr:
        rows.append(("grazing rays (silhouettes)", "users' reports (reference notes)", "(qualitative)",
                     ", ".join(f"{m} {_pct(v)}" for m, v in gr.items()) + " disagree with exact on 'near_miss'", "failure_cases"))
    far = _get(doc, "failure_cases", "far_float32")
    if far:
        d = far["disagreement"]["phantom float32"]
        rows.append(("float32 far from the origin", "(ours)", "-",
                     "phantom float32 disagreement at " + ", ".join(f"{D:g} L: {_pct(v)}" for D, v in zip(far["distances"], d)),
                     "failure_cases"))
    tr = doc["scripts"].get("dt_curves", {}).get("numbers")
    if tr:
        rows.append(("iteration as described (Python tracer vs the library)", "paper Sec. 4, Appendix A", "-",
                     f"{tr.get('tracer_agree')}/{tr.get('tracer_pairs')} pairs identical (hit, t, s, evaluations)", "dt_curves"))
    th = doc["scripts"].get("triangle_headline", {}).get("numbers")
    if th:
        ours = f"phantom/ribbons {_f(th.get('ratio_vs_ribbons'))}x" + "".join(
            f", phantom/{k} {_f(v)}x" for k, v in (th.get("ratio_vs_tubes") or {}).items())
        rows.append(("phantom at ~2/3 of ray-triangle speed", "abstract", "0.67x",
                     f"{ours} (ratio to paper {_f(th.get('ratio_vs_ribbons', 0) / 0.67 if th.get('ratio_vs_ribbons') else None)}; "
                     f"{th.get('n_segments')} curly segments, {th.get('rays')} primary rays, same BVH core, watertight triangles)",
                     "triangle_headline"))
    else:
        rows.append(("phantom at ~2/3 of ray-triangle speed", "abstract", "0.67x", "n/a (triangle_headline not run)", "-"))
    ss = doc["scripts"].get("scene_speed", {}).get("numbers")
    if ss and ss.get("results"):
        for n_seg, r in ss["results"].items():
            peer = r.get("embree (peer)", {}).get("rays_per_s")
            ph = r.get("phantom", {}).get("rays_per_s")
            txt = ", ".join(f"{m} {_f(v.get('rays_per_s'), '{:.3g}')}" for m, v in r.items())
            rows.append((f"scene rays/s, {n_seg} curly segments", "paper Sec. 6 (CPU / GPU scene timings)",
                         "(their hardware)", txt + (f"; phantom / Embree {_f(ph / peer, '{:.3f}')}x" if ph and peer else ""),
                         "scene_speed"))
    hr = doc["scripts"].get("hair_renders", {}).get("numbers")
    if hr and hr.get("results"):
        parts = []
        for model, r in hr["results"].items():
            parts.append(f"{model}: " + ", ".join(
                f"{m} FH {_pct(v.get('false_hit'))} FM {_pct(v.get('false_miss'))} p99 {_f(v.get('depth_err_p99_r'), '{:.1e}')} r"
                for m, v in r.items() if m != "exact"))
        rows.append(("hair images agree with the exact surface", "paper Sec. 6 (renders, 1 + 4 AO)", "(qualitative)",
                     "; ".join(parts) + " of pixels vs exact", "hair_renders"))
    rows.append(("GPU yarn timings", "talk", "Titan Xp table", "not reproduced (no GPU run here)", "-"))
    return rows


def _run_line(r):
    """One run (full, `--quick`, or `--only` a few scripts), as the README's header says it."""
    cpu, load = r.get("total_cpu_seconds"), r.get("load_average")
    what = ("`--quick`" if r["quick"] else "full") if not r.get("only") else (
        f"`--only {','.join(r['only'])}`" + (" `--quick`" if r["quick"] else "")
        + " (those scripts only)")
    return (f"{what}, device {r['device']}, {r['total_seconds']:.0f} s wall in all"
            + (f" ({cpu:.0f} s CPU)" if cpu is not None else "")
            + (f" in {r['jobs']} processes" if r.get("jobs", 1) > 1 else "")
            + (f", load average at the end {load[0]:.1f}" if load else "")
            + f", {r['generated']}")


def write_readme(path, doc):
    lines = [BEGIN, "", f"Run: {_run_line(doc)}. Numbers from figures/numbers.json."]
    for r in doc.get("partial_runs", []):
        if r is not doc and r.get("generated") != doc.get("generated"):
            lines.append(f"Updated since by a partial run: {_run_line(r)}; only the rows marked "
                         f"with its date come from it.")
    lines.append("")
    lines += ["### Figures", "", "| script | output | seconds (wall / CPU) | what it shows |", "|---|---|---|---|"]
    for name, e in doc["scripts"].items():
        figs = ", ".join(f"[{f}](../{f})" for f in e.get("figures", [])) or "-"
        status = "" if e.get("ok") else " **(failed on this run)**"
        if e.get("skipped"):
            status = f" (skipped: {e['skipped']})"
        if e.get("partial_run") and e["partial_run"] != doc.get("generated"):
            status += f" (from the partial run of {e['partial_run']})"
        secs = f"{e.get('seconds', 0):.0f}" + (f" / {e['cpu_seconds']:.0f}" if "cpu_seconds" in e else "")
        lines.append(f"| [{e['script']}](../{e['script']}) | {figs} | {secs} | {e.get('title', name)}{status} |")
    lines += ["", "### Claims: the paper's number and ours", "",
              "| claim | source | paper | ours | script |", "|---|---|---|---|---|"]
    for c in _claims(doc):
        lines.append("| " + " | ".join(str(x).replace("\n", " ").replace("|", "\\|") for x in c) + " |")
    known = {"dt_curves", "iterations_illustrated", "curve_images", "convergence_counts", "failure_cases",
             "accuracy_vs_thickness", "speed_table", "hair_renders", "triangle_headline", "scene_speed"}
    others = [(n, e) for n, e in doc["scripts"].items() if n not in known and isinstance(e.get("numbers"), dict)]
    rows = [f"| {n} | {k} | {v:.4g} |" if isinstance(v, float) else f"| {n} | {k} | {v} |"
            for n, e in others for k, v in e["numbers"].items() if isinstance(v, (int, float, str, bool))]
    if rows:
        lines += ["", "### Numbers of the other experiments (top-level scalars)", "", "| script | key | value |", "|---|---|---|"]
        lines += rows
    sp = _get(doc, "speed_table", "markdown")
    if sp:
        lines += ["", "### Speed table (experiments/speed_table.py)", "", sp.strip()]
    lines += ["", END]
    text = path.read_text() if path.exists() else ""
    block = "\n".join(lines)
    if BEGIN in text and END in text:
        head, rest = text.split(BEGIN, 1)
        tail = rest.split(END, 1)[1]
        text = head + block + tail
    else:
        text = text.rstrip() + "\n\n" + block + "\n"
    path.write_text(text)


def _parse(argv):
    p = argparse.ArgumentParser(
        prog="python -m paper_repro",
        description="Run every experiment (figures/ and the generated part of paper_repro/README.md).")
    p.add_argument("--quick", action="store_true", help="the small version (what CI runs)")
    p.add_argument("--only", type=lambda s: set(s.split(",")), default=None,
                   help="comma-separated script names: run those only (updates their entries)")
    p.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1),
                   help="worker processes (default 2, or 1 on a one-core machine)")
    p.add_argument("--no-readme", action="store_true", help="do not rewrite the README part")
    p.add_argument("--readme-only", action="store_true",
                   help="only rewrite the README part from figures/numbers.json")
    p.add_argument("--worker", type=pathlib.Path, help=argparse.SUPPRESS)  # internal
    return p.parse_args(argv)


def main(argv=None):
    args = _parse(sys.argv[1:] if argv is None else argv)
    quick, only, jobs = args.quick, args.only, args.jobs
    if args.readme_only:  # regenerate the README part from figures/numbers.json
        write_readme(README, json.loads((FIGURES / "numbers.json").read_text()))
        return 0
    if args.worker is not None:  # one of the processes of a parallel run: results to a file only
        results, total, device = run_all(quick, only, exclusive=False)
        args.worker.write_text(json.dumps({"results": results, "device": device}))
        return 0
    cpu0 = _cpu()
    if jobs > 1:
        results, total, device = run_parallel(quick, only, jobs)
    else:
        results, total, device = run_all(quick, only)
    cpu = _cpu() - cpu0
    FIGURES.mkdir(exist_ok=True)
    path = FIGURES / "numbers.json"
    run = {  # this run, as the README's header states it
        "quick": quick,
        "device": device,
        "total_seconds": round(total, 1),
        "total_cpu_seconds": round(cpu, 1),
        "jobs": jobs,
        "load_average": [round(x, 2) for x in os.getloadavg()] if hasattr(os, "getloadavg") else None,
        "generated": time.strftime("%Y-%m-%d %H:%M:%S"),
    }
    doc = dict(run, scripts=results)
    if only:  # a partial run updates its scripts' entries only; the header keeps its run's
        # line and names this run beside it, and its scripts' rows are marked with its date
        run["only"] = sorted(results)
        for e in results.values():
            e["partial_run"] = run["generated"]
        prev = json.loads(path.read_text()) if path.exists() else {}
        names = {n for n, _ in discover()}
        scripts = {k: v for k, v in prev.get("scripts", {}).items() if k in names}
        # the run the header names: the last full run, else the first partial one (its line
        # then says which scripts it ran)
        base = {k: prev[k] for k in run if k in prev} if "generated" in prev else dict(run)
        doc = dict(base, scripts={**scripts, **results},
                   partial_runs=(prev.get("partial_runs", []) + [run])[-5:])
    path.write_text(json.dumps(doc, indent=1))
    print(f"wrote {path}", flush=True)
    if not args.no_readme:
        write_readme(README, doc)
        print(f"wrote {README} (generated part)", flush=True)
    print(f"paper_repro: total {total:.0f} s wall, {cpu:.0f} s CPU (user+sys, this process and its workers)", flush=True)
    return 0 if all(r.get("ok") for r in results.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
