"""A package module as it was at an older git revision, loaded beside this tree's, for the
A/B benchmarks (`bench_traversal.py --old REV`, `bench_warp.py --old REV`)."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def module_at(rev: str, path: str, name: str, edit=None):
    """The file `path` (relative to the repository root) at git revision `rev`, written to
    a temporary file (Warp reads kernels from their source file) and imported as module
    `name`; `edit(source) -> source` may rename things first, so both trees coexist."""
    src = subprocess.run(["git", "-C", ROOT, "show", f"{rev}:{path}"],
                         capture_output=True, text=True, check=True).stdout
    if edit is not None:
        src = edit(src)
    file = os.path.join(tempfile.mkdtemp(), os.path.basename(path))
    with open(file, "w") as f:
        f.write(src)
    spec = importlib.util.spec_from_file_location(name, file)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod
