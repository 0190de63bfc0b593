"""What every benchmark here needs: the machine's CPU model and a warmed-up median timer."""

from __future__ import annotations

import platform
import statistics
import time


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def median_seconds(fn, reps: int, clock=time.perf_counter) -> float:
    """Median time of `reps` calls of fn by `clock`, after one warm-up call: wall time by default;
    time.process_time gives CPU time, which does not count the time other jobs hold the core, so it
    varies less on a shared machine."""
    fn()
    times = []
    for _ in range(reps):
        t0 = clock()
        fn()
        times.append(clock() - t0)
    return statistics.median(times)
