"""Process memory readings shared by the benchmark scripts (Linux /proc; NaN elsewhere)."""

from __future__ import annotations

import resource


def rss_mb() -> float:
    """Current resident set size [MB]."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return float(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def peak_mb() -> float:
    """Peak resident set size of this process so far [MB]."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
