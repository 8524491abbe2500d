"""Peak resident memory of this process and its children, sampled while a benchmark runs."""

from __future__ import annotations

import threading
import time

import psutil


def tree_rss() -> int:
    """Resident memory (bytes) of this process plus every child process now alive."""
    me = psutil.Process()
    total = 0
    for process in [me, *me.children(recursive=True)]:
        try:
            total += process.memory_info().rss
        except psutil.NoSuchProcess:
            pass
    return total


class PeakMemory(threading.Thread):
    """Samples ``tree_rss`` every 50 ms until ``stop`` is set; ``peak`` is the largest seen.

    A sample walks the process tree (about 5 ms of CPU); ``cpu_seconds`` is what the sampling
    has cost, for a benchmark to take out of the CPU time it reports.
    """

    def __init__(self) -> None:
        super().__init__(daemon=True)
        self.peak = 0
        self.cpu_seconds = 0.0
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            self.peak = max(self.peak, tree_rss())
            self.cpu_seconds = time.thread_time()
            time.sleep(0.05)

    def reset(self) -> None:
        """Start the peak again from the memory in use now."""
        self.peak = tree_rss()
