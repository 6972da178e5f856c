"""Choosing numba's thread count as a run goes, by timing the step at two counts (opt-in).

On this project's 2-core VM a second thread's worth switches over minutes: on one state in one
process the step took 0.62-0.76x one thread's time in some minutes and 1.5-2.2x in others, while one
thread stayed steady (docs/performance.md, "The second thread on this machine comes and goes"). A
count fixed for the run pays for the bad minutes. ``AdaptiveThreads`` runs at the largest count,
and every ``probe_every_s`` seconds of stepping it runs about ``probe_s`` seconds at a neighbouring
count (half, or back up to double), the first after ``first_probe_s``: a probe that is faster by more than ``margin`` than the same length
of stepping just before it becomes the count. A probe costs at most ``probe_s`` at the slower count
per ``probe_every_s`` (about 1 % at the defaults where nothing changes).

Safe for the numbers: a step's results do not depend on the thread count (every parallel kernel
works in fixed blocks, ``engine/_jit.py``; tests/test_determinism.py), so switching between chunks
changes the time only. The class holds no numerics: the protocol asks it for the count of each
piece of steps and tells it how long the piece took (``ProtocolRunner._advance``).
"""


from collections import deque


class AdaptiveThreads:
    """The thread count for each piece of a run, from the pace of the pieces before it."""

    def __init__(self, most, probe_every_s=60.0, probe_s=1.0, margin=0.1, first_probe_s=5.0):
        if most < 1:
            raise ValueError(f"most: at least one thread, not {most}")
        self.most = int(most)
        self.current = self.most
        self.probe_every_s = float(probe_every_s)
        self.probe_s = float(probe_s)
        self.margin = float(margin)
        self.probing = None            # the count being probed, or None
        # Stepping since the last probe ended, s; the first probe comes after first_probe_s (a run
        # that starts on a busy host should not wait a minute to find out).
        self._since_probe_s = float(probe_every_s) - min(float(first_probe_s), float(probe_every_s))
        self._recent = deque()         # (steps, seconds) of the current count's latest pieces
        self._recent_steps = 0         # ... and their sums, kept as they come and go
        self._recent_s = 0.0
        self._probe = [0, 0.0]         # steps, seconds of the probe so far
        self._go_down = True           # the next probe: half the count, or double it
        self.switches = []             # (from, to) in order: what the run did

    def threads(self):
        """The count to run the next piece at."""
        # (A probe needs the current count's pace to compare with: at least one piece since the last.)
        if self.probing is None and self._recent and self._since_probe_s >= self.probe_every_s:
            other = self._neighbour()
            if other is not None:
                self.probing = other
                self._probe = [0, 0.0]
            else:
                self._since_probe_s = 0.0
        return self.current if self.probing is None else self.probing

    def record(self, threads, steps, seconds):
        """A piece of ``steps`` steps ran at ``threads`` threads in ``seconds``."""
        if steps <= 0:
            return
        if self.probing is not None and threads == self.probing:
            self._probe[0] += steps
            self._probe[1] += seconds
            if self._probe[1] >= self.probe_s:
                self._decide()
            return
        self._since_probe_s += seconds
        self._recent.append((steps, seconds))
        self._recent_steps += steps
        self._recent_s += seconds
        # Keep about probe_s of the latest stepping: the pace the probe is compared with.
        while len(self._recent) > 1 and self._recent_s - self._recent[0][1] >= self.probe_s:
            old_steps, old_s = self._recent.popleft()
            self._recent_steps -= old_steps
            self._recent_s -= old_s

    def _neighbour(self):
        down = self.current // 2 if self.current > 1 else None
        up = min(self.current * 2, self.most) if self.current < self.most else None
        first, second = (down, up) if self._go_down else (up, down)
        self._go_down = not self._go_down
        return first if first is not None else second

    def _decide(self):
        if self._recent_steps:
            pace_now = self._recent_s / self._recent_steps
            pace_probe = self._probe[1] / self._probe[0]
            if pace_probe < (1.0 - self.margin) * pace_now:
                self.switches.append((self.current, self.probing))
                self.current = self.probing
                self._recent.clear()
                self._recent_steps, self._recent_s = 0, 0.0
        self.probing = None
        self._since_probe_s = 0.0
