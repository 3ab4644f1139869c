"""One warning when a real-time control loop feeds the policy frames at another rate than its training data's.

The memory's push schedule counts frames (one memory frame per ``subsample_ratio``, ``cache_size`` of them in
the observation cache), so a policy trained on 50 fps data and run at 30 Hz remembers 1.7x further back in
seconds than it learned to, and nothing fails visibly.

Only a *paced* loop's wall-clock rate is the frame rate. ``lerobot-rollout`` and ``lerobot-record`` sleep until
the next period, so their frame intervals stay nearly constant although the policy's own time varies a lot (a
decision tick denoises a whole chunk, the other ticks pop a queue): the sleep absorbs it. ``lerobot-eval`` and
simulators run as fast as they can, and that variation passes straight into their intervals. The check
therefore judges the rate only over windows whose intervals vary less than half as much as the policy's time;
windows where the policy's time varies by less than half its median (a decision every tick: jitter only) are
not judged.
"""

from __future__ import annotations

import logging
import statistics
import time
from collections import deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager


class ControlRateCheck:
    def __init__(self, fps: float | None, window: int = 16, tolerance: float = 0.2,
                 clock: Callable[[], float] = time.perf_counter):
        self.fps = fps
        self.window = window
        self.tolerance = tolerance
        self.clock = clock
        self.warned = False
        self._depth = 0  # select_action calls predict_action_chunk: one frame, timed once
        self._starts: deque[float] = deque(maxlen=window + 1)
        self._busy: deque[float] = deque(maxlen=window + 1)

    def reset(self) -> None:
        """An episode boundary: the pause between episodes is not a frame interval."""
        self._starts.clear()
        self._busy.clear()

    @contextmanager
    def frame(self) -> Iterator[None]:
        """Time one observed frame's policy call (re-entrant: nested calls count once)."""
        if self._depth or self.warned or not self.fps:
            yield
            return
        self._depth += 1
        start = self.clock()
        try:
            yield
        finally:
            self._depth -= 1
            self._record(start, self.clock() - start)

    def _record(self, start: float, busy: float) -> None:
        self._starts.append(start)
        self._busy.append(busy)
        if len(self._starts) <= self.window:
            return
        starts = list(self._starts)
        intervals = [b - a for a, b in zip(starts, starts[1:])]  # (window,)
        # interval j spans frame j's policy call: compare with the same frames' busy times (the window's last
        # frame starts no interval, and a slow last call alone would make a steady unpaced loop look paced)
        covered = list(self._busy)[:-1]  # (window,)
        busy_spread = max(covered) - min(covered)
        self.reset()  # judge disjoint windows
        # a decision every frame varies by jitter only (and by float noise when steady): not judged
        varies = busy_spread > 0.5 * statistics.median(covered)
        paced = varies and max(intervals) - min(intervals) < 0.5 * busy_spread
        if not paced:
            return
        rate = 1.0 / statistics.median(intervals)
        if abs(rate / self.fps - 1.0) > self.tolerance:
            self.warned = True
            logging.warning(
                "VPWEM receives frames at %.1f Hz from a paced control loop but was trained on %g fps data: its memory "
                "schedule counts frames, so it now remembers a different span of time than it learned. Run the loop "
                "at %g Hz (lerobot-rollout --fps=%g) or train on data recorded at this rate.",
                rate, self.fps, self.fps, self.fps,
            )
