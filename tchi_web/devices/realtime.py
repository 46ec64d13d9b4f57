"""Fixed-rate timing for the servo loop and the emulator: priority, waiting, and their scope.

A Python loop at 1 kHz misses its 2 ms budget because of late wake-ups from sleep, the GIL held
by another thread, and garbage collection inside a tick, rarely because of its own work. This
module holds the three remedies, each with its figures named:

- `realtime_priority`: SCHED_FIFO for the calling thread (root or CAP_SYS_NICE), which removes
  most late wake-ups;
- `wait_until`: sleep to just before a deadline and spin the rest, collecting young garbage in
  the slack instead of inside a tick;
- `realtime_section`: a short thread switch interval and frozen old objects for the duration of
  a run, both process-wide and both put back when the run ends.
"""

from __future__ import annotations

import gc
import os
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np

__all__ = [
    "EMULATOR_PRIORITY",
    "RING_SLACK",
    "RING_TICKS",
    "SERVO_PRIORITY",
    "PeriodRing",
    "PeriodTally",
    "priority_granted",
    "realtime_priority",
    "realtime_section",
    "spin_margin_s",
    "wait_until",
]

SERVO_PRIORITY = 40
"""SCHED_FIFO level of the servo loop (1-99; above ordinary threads, below kernel work)."""
EMULATOR_PRIORITY = 30
"""SCHED_FIFO level of the device emulator, below the host's loop on a shared machine."""

SPIN_MARGIN_FIFO_S = 0.00015
"""Spin before a deadline under SCHED_FIFO, s: the OS then wakes a thread within ~0.1 ms."""
SPIN_MARGIN_NORMAL_S = 0.0006
"""Spin before a deadline without it, s: ordinary sleeps overshoot by up to ~0.5 ms."""
SPIN_SHARE = 0.15
"""The most of a period the loop spins (at 4 kHz 37.5 µs of 250): a thread under SCHED_FIFO that
spins most of every period uses up the kernel's real-time budget (sched_rt_runtime_us, 95% of
each second) and is then stopped for the rest of the second, 50 ms."""
SLEEP_MIN_S = 0.0001
"""A sleep shorter than this (s) is not worth the system call: spin instead."""
GC_SLACK_S = 0.0008
"""Collect young garbage before a deadline only when at least this much time is left, s."""
GC_YOUNG_COLLECT_AT = 350
"""Collect generation 0 in the slack once it holds this many new objects: half of Python's
default threshold (700), so that a tick never reaches the threshold and collects inside."""
RING_TICKS = 1 << 16
"""Tick start times kept for the live timing read-outs (65 s at 1 kHz, 16 s at 4 kHz)."""
RING_SLACK = 1 << 12
"""Ring slots a reader leaves unread (1 s at 4 kHz): the writer overwrites the oldest while a
long window is read (a 20 s window at 4 kHz read the ring whole, its oldest slots already the
newest: a period of minus the whole window)."""
OVER_BUDGET_PERIODS = 2
"""A tick period longer than this many nominal periods is over budget (2 ms at 1 kHz)."""
SWITCH_INTERVAL_S = 0.0005
"""Python's thread switch interval during a run, s (default 5 ms): a thread busy in pure
Python (a web server encoding frames) gives the GIL back to the loop within 0.5 ms."""


def realtime_priority(level: int = SERVO_PRIORITY) -> str:
    """Ask the OS to run the calling thread under SCHED_FIFO at ``level``.

    Returns what the thread got: ``"SCHED_FIFO <level>"`` or ``"normal"`` (no permission, or
    no such policy on this OS).
    """
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(level))
    except (AttributeError, PermissionError, OSError):
        return "normal"
    return f"SCHED_FIFO {level}"


def priority_granted(priority: str) -> bool:
    """Whether a `realtime_priority` answer is a real-time policy."""
    return priority.startswith("SCHED_FIFO")


def spin_margin_s(priority: str, period_s: float = 1e-3) -> float:
    """How long to spin before each deadline (s) for the priority the thread got, at most
    `SPIN_SHARE` of the loop's period (s)."""
    margin = SPIN_MARGIN_FIFO_S if priority_granted(priority) else SPIN_MARGIN_NORMAL_S
    return min(margin, SPIN_SHARE * period_s)


def wait_until(deadline: float, spin_s: float) -> None:
    """Sleep until ``spin_s`` before ``deadline`` (perf_counter, s), then spin to it.

    Young-generation garbage is collected here when there is slack for it (`GC_SLACK_S`), so
    that the collector does not run inside the next tick.
    """
    clock = time.perf_counter
    delay = deadline - clock()
    if delay > GC_SLACK_S and gc.get_count()[0] > GC_YOUNG_COLLECT_AT:
        gc.collect(0)
        delay = deadline - clock()
    if delay > spin_s + SLEEP_MIN_S:
        time.sleep(delay - spin_s)
    while clock() < deadline:
        pass


@contextmanager
def realtime_section(switch_interval_s: float = SWITCH_INTERVAL_S) -> Iterator[None]:
    """For the duration of a run: a short thread switch interval and frozen old objects.

    Both settings are process-wide; both are put back when the block ends (also on an error):
    the switch interval to what it was, and the objects frozen here thawed again.
    """
    previous = sys.getswitchinterval()
    frozen_before = gc.get_freeze_count()
    sys.setswitchinterval(min(previous, switch_interval_s))
    if frozen_before == 0:
        gc.freeze()  # what exists now is never scanned again during the run
    try:
        yield
    finally:
        sys.setswitchinterval(previous)
        if frozen_before == 0:
            gc.unfreeze()


class PeriodTally:
    """Figures of a run's tick periods in bounded memory, however long it runs.

    A histogram of the jitter |period - nominal| in `BIN_S` bins up to 20 ms (the last bin
    holds everything longer), the count of periods over `OVER_BUDGET_PERIODS` nominal ones
    (``over_budget``), and the first and last start.
    """

    BIN_S = 1e-7
    """Histogram bin width, s (0.1 µs)."""
    BINS = 200_001

    def __init__(self, period_s: float):
        self.period_s = period_s
        self.budget_s = OVER_BUDGET_PERIODS * period_s
        self.bins = [0] * self.BINS
        self.periods = 0
        self.over_budget = 0
        self.first = self.last = 0.0
        self._started = False

    def add(self, start_s: float) -> None:
        """Count the period ending at this tick start (perf_counter, s)."""
        if not self._started:
            self.first = self.last = start_s
            self._started = True
            return
        period = start_s - self.last
        self.last = start_s
        self.periods += 1
        self.over_budget += period > self.budget_s
        self.bins[min(int(abs(period - self.period_s) / self.BIN_S), self.BINS - 1)] += 1

    def jitter_percentile_ms(self, q: float) -> float:
        """The q-th percentile of the jitter (the middle of its bin), ms."""
        return _binned_percentile(self.bins, self.periods, q, self.BIN_S) * 1e3


class WorkTally:
    """How long each tick's work takes (from its start to the wait for the next), in bounded
    memory: a histogram of `BIN_S` bins up to 2 ms (the last bin holds everything longer)."""

    BIN_S = 1e-7
    """Histogram bin width, s (0.1 µs)."""
    BINS = 20_001

    def __init__(self) -> None:
        self.bins = [0] * self.BINS
        self.ticks = 0

    def add(self, work_s: float) -> None:
        """Count one tick's work, s."""
        self.ticks += 1
        self.bins[min(int(work_s / self.BIN_S), self.BINS - 1)] += 1

    def percentile_us(self, q: float) -> float:
        """The q-th percentile of the ticks' work (the middle of its bin), µs; 0 before any."""
        if self.ticks == 0:
            return 0.0
        return _binned_percentile(self.bins, self.ticks, q, self.BIN_S) * 1e6


def _binned_percentile(bins: list[int], count: int, q: float, bin_s: float) -> float:
    """The q-th percentile of ``count`` values histogrammed in ``bins`` of ``bin_s`` (s): the
    middle of its bin, s (the last bin's middle when the rank falls past them)."""
    rank = q / 100.0 * (count - 1)
    seen = 0
    for i, n in enumerate(bins):
        seen += n
        if seen > rank:
            return (i + 0.5) * bin_s
    return (len(bins) - 0.5) * bin_s


class PeriodRing:
    """The last `RING_TICKS` tick start times (s), for live timing read-outs.

    ``buffer`` holds the times in slots 0 .. RING_TICKS - 1 and the count of ticks in the last
    slot; it may be shared memory, written by one process (`add`) and read by another
    (`recent_periods`). The writer stores a time before the count that covers it, and the
    reader reads the count first, so it never reads a slot that is not yet written (a double
    is written whole on every platform CPython supports).
    """

    def __init__(self, buffer: np.ndarray | None = None):
        self.buffer = np.zeros(RING_TICKS + 1) if buffer is None else buffer
        if self.buffer.shape != (RING_TICKS + 1,):
            raise ValueError(f"a period ring needs {RING_TICKS + 1} doubles")
        self._count = int(self.buffer[RING_TICKS])

    def add(self, start_s: float) -> None:
        """Record one tick start (perf_counter, s)."""
        self.buffer[self._count % RING_TICKS] = start_s
        self._count += 1
        self.buffer[RING_TICKS] = self._count

    def recent_periods(self, seconds: float, period_s: float) -> np.ndarray:
        """Periods between the tick starts of about the last ``seconds`` (s), oldest first; at
        most `RING_TICKS` - `RING_SLACK` of them (the writer goes on while they are read)."""
        total = int(self.buffer[RING_TICKS])
        n = min(total, RING_TICKS - RING_SLACK, int(seconds / period_s) + 1)
        return np.diff(self.buffer[np.arange(total - n, total) % RING_TICKS])
