"""Progress reporting for long eager calls (a host-level loop over chunks).

One small helper shared by `pj.intersect`, scene tracing and rendering. A caller passes
`progress=`:

- `None` or `False` (the default everywhere): nothing is reported, nothing is imported;
- `True`: a text bar on stderr: `tqdm` when it is installed, otherwise a minimal built-in
  bar (tqdm is not a dependency: a bar that redraws a line needs nothing it provides);
- a callable `progress(done, total)`: called with the number of items done so far (ints,
  non-decreasing, the last call has `done == total`).

Usage in a host loop:

```python
with reporter(progress, total=n, desc="pj.intersect") as report:
    for start in range(0, n, chunk):
        ...                                  # one jitted call on items [start, stop)
        report(min(start + chunk, n))        # absolute count of items done
```

`report` takes the absolute count (not an increment), so a loop whose last chunk overlaps
the previous one (`pj.intersect` re-runs the tail chunk at full size) reports correctly.
Inside `jax.jit` nothing can be reported (there is no host loop); callers pass `None` there.
"""

from __future__ import annotations

import sys
import time
from typing import Callable, Union

ProgressArg = Union[None, bool, Callable[[int, int], object]]


class _TextBar:
    """A minimal single-line bar on stderr, redrawn at most every `interval` seconds."""

    def __init__(self, total: int, desc: str, interval: float = 0.2, stream=None):
        self.total = total
        self.desc = desc
        self.interval = interval
        self.stream = sys.stderr if stream is None else stream
        self.start = time.perf_counter()
        self.last = -float("inf")

    def __call__(self, done: int, total: int):
        now = time.perf_counter()
        if done < total and now - self.last < self.interval:
            return
        self.last = now
        frac = done / total if total else 1.0
        width = 30
        fill = int(round(width * frac))
        elapsed = now - self.start
        rate = done / elapsed if elapsed > 0 else 0.0
        eta = (total - done) / rate if rate > 0 else float("nan")
        line = (
            f"\r{self.desc}: {100 * frac:5.1f}% |{'#' * fill}{'.' * (width - fill)}| "
            f"{done}/{total} [{elapsed:.1f}s, {rate:.3g}/s, eta {eta:.1f}s]"
        )
        self.stream.write(line)
        if done >= total:
            self.stream.write("\n")
        self.stream.flush()


class _TqdmBar:
    def __init__(self, total: int, desc: str):
        import tqdm

        self.bar = tqdm.tqdm(total=total, desc=desc, unit="pair", unit_scale=True)
        self.n = 0

    def __call__(self, done: int, total: int):
        if done > self.n:
            self.bar.update(done - self.n)
            self.n = done

    def close(self):
        self.bar.close()


class Reporter:
    """Reports absolute counts to a `progress=` target; a no-op when progress is off.

    **Arguments:**

    - `progress`: `None`/`False`, `True`, or a callable `progress(done, total)`.
    - `total`: the number of items the loop will do.
    - `desc`: a label for the text bar.

    Calls are forwarded only when the count grows (so the callable sees strictly increasing
    counts), and `close()` makes sure the last reported count is `total` when the loop
    completed. Use as a context manager; on an exception nothing more is reported.
    """

    def __init__(self, progress: ProgressArg, total: int, desc: str = "phantom_jax"):
        if progress is not None and not isinstance(progress, bool) and not callable(progress):
            raise ValueError(
                f"progress must be None, a bool or a callable progress(done, total); "
                f"got {progress!r}"
            )
        self.total = int(total)
        self.done = 0
        self._target = None
        if progress is True:
            try:
                self._target = _TqdmBar(self.total, desc)
            except ImportError:
                self._target = _TextBar(self.total, desc)
        elif callable(progress):
            self._target = progress

    @property
    def active(self) -> bool:
        return self._target is not None

    def __call__(self, done: int):
        done = min(int(done), self.total)
        if self._target is None or done <= self.done:
            return
        self.done = done
        self._target(done, self.total)

    def close(self, completed: bool = True):
        if self._target is None:
            return
        if completed and self.done < self.total:
            self(self.total)
        if isinstance(self._target, _TqdmBar):
            self._target.close()
        self._target = None

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        self.close(completed=exc_type is None)
        return False


def reporter(progress: ProgressArg, total: int, desc: str = "phantom_jax") -> Reporter:
    """A `Reporter` for a loop over `total` items (see the module docstring)."""
    return Reporter(progress, total, desc)
