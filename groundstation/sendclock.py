"""The target stream's schedule, and how regular it was.

The sender wakes on a fixed grid (``period`` apart, not ``period`` after its last wake), so a
slow send does not lower the rate; a sender woken too late skips the missed slots instead of
sending a burst. ``stream_figures`` summarises the times targets went on the wire: onboard
holds the vehicle when no target arrives for 0.3 s, so the worst gap is what matters.
"""

from __future__ import annotations

import numpy as np


class SendClock:
    def __init__(self, period_s: float) -> None:
        self.period_s = period_s

    def next_due(self, due: float, now: float) -> float:
        """The next slot after ``due`` (skipping those already more than a period past)."""
        nxt = due + self.period_s
        if nxt < now - self.period_s:
            nxt += int((now - nxt) / self.period_s) * self.period_s
        return nxt


def stream_figures(times: np.ndarray) -> dict[str, float] | None:
    """Rate and period percentiles of the sends at ``times`` (s); a NaN marks a pause of the
    stream (nothing to send: disarmed, landing), and the gap across it is not a period. None
    until there are ten periods to measure."""
    periods = np.diff(np.asarray(times, float))
    periods = periods[np.isfinite(periods)]
    if len(periods) < 10:
        return None
    ms = 1e3 * periods
    return {
        "rate_hz": 1e3 / float(np.mean(ms)),
        "period_ms_p50": float(np.percentile(ms, 50)),
        "period_ms_p99": float(np.percentile(ms, 99)),
        "period_ms_max": float(np.max(ms)),
    }
