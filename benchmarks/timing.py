"""Honest timing for the benchmarks: interleaved runs, CPU time beside wall time, ratios per
repetition.

Every benchmark compares programs in one process. Timing them one after the other lets a
burst of load on a shared machine land on one program only, so here each repetition runs
every program once, in an order that rotates from one repetition to the next, and the ratio
between two programs is taken *within* a repetition. The figures reported are the median and
the minimum of those per-repetition ratios, in CPU time (``time.process_time``, with one BLAS
and one torch thread, so CPU time is the work done) and in wall time beside it.

Import from a benchmark script run as ``python benchmarks/<name>.py`` (its folder is first on
``sys.path``)::

    from timing import interleave, machine_line, ratio_table
"""

from __future__ import annotations

import os
import platform
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass, field


@dataclass
class Timings:
    """Per-repetition times of one program: ``cpu[i]`` and ``wall[i]`` in seconds per call."""

    name: str
    cpu: list[float] = field(default_factory=list)
    wall: list[float] = field(default_factory=list)
    calls: int = 1
    result: object = None


def _measure(fn: Callable[[], object], calls: int) -> tuple[float, float, object]:
    result = None
    cpu0, wall0 = time.process_time(), time.perf_counter()
    for _ in range(calls):
        result = fn()
    return ((time.process_time() - cpu0) / calls, (time.perf_counter() - wall0) / calls, result)


def interleave(programs: dict[str, Callable[[], object]], repeats: int,
               min_seconds: float = 0.05) -> dict[str, Timings]:
    """Time every program ``repeats`` times, interleaved.

    Before the first repetition each program is called once (a warm-up, also its result) and
    given as many calls per measurement as make one measurement last about ``min_seconds``,
    so that short programs are not measured below the clock's resolution. Repetition ``i``
    runs the programs in the order rotated by ``i``.

    Returns:
        ``{name: Timings}``, with the last result of each program.
    """
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    names = list(programs)
    out = {}
    for name in names:
        _, wall, result = _measure(programs[name], 1)
        out[name] = Timings(name, calls=max(1, int(min_seconds / max(wall, 1e-9))), result=result)
    for i in range(repeats):
        for name in names[i % len(names):] + names[:i % len(names)]:
            cpu, wall, result = _measure(programs[name], out[name].calls)
            out[name].cpu.append(cpu)
            out[name].wall.append(wall)
            out[name].result = result
    return out


def ratios(slow: Timings, fast: Timings, clock: str = "cpu") -> list[float]:
    """``slow / fast`` per repetition, on ``clock`` (``"cpu"`` or ``"wall"``)."""
    a, b = getattr(slow, clock), getattr(fast, clock)
    return [x / y for x, y in zip(a, b, strict=True)]


def ratio_text(slow: Timings, fast: Timings) -> str:
    """``"18.4x (min 17.9x); wall 18.0x (min 15.2x)"``: median and min of the per-repetition
    ratios in CPU time, then in wall time."""
    cpu, wall = ratios(slow, fast, "cpu"), ratios(slow, fast, "wall")
    return (f"{statistics.median(cpu):.1f}x (min {min(cpu):.1f}x); wall "
            f"{statistics.median(wall):.1f}x (min {min(wall):.1f}x)")


def per_call(t: Timings, unit: float = 1e-3, digits: int = 2) -> str:
    """Median CPU and wall time per call, in ``unit`` seconds (ms by default)."""
    suffix = {1.0: "s", 1e-3: "ms", 1e-6: "us"}[unit]
    return (f"{statistics.median(t.cpu) / unit:.{digits}f} {suffix} "
            f"(wall {statistics.median(t.wall) / unit:.{digits}f} {suffix})")


def load() -> str:
    """The machine's load averages over 1, 5 and 15 minutes."""
    return "load average " + " ".join(f"{x:.2f}" for x in os.getloadavg())


def machine_line(*extra: str) -> str:
    """Date, Python, CPU count and model, thread settings, load: the first line of a record."""
    cpu = "unknown CPU"
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f
                        if line.startswith("model name")), cpu)
    except OSError:
        pass
    threads = ", ".join(f"{k}={os.environ[k]}" for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS")
                        if k in os.environ)
    parts = [time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
             f"python {platform.python_version()}", *extra,
             f"{os.cpu_count()} CPUs ({cpu})", threads, load()]
    return ", ".join(p for p in parts if p)
