"""When a supervised process may be started again: at most ``burst`` restarts within any
``window_s`` seconds, as systemd's ``StartLimitBurst`` / ``StartLimitIntervalSec`` and OTP's
intensity/period. A process that crashes now and then over a long run keeps being
restarted; one that crash-loops is given up on. The default is 5 in 60 s rather than
systemd's 5 in 10 s: a service here takes seconds to start (torch) and backs off between
tries, so 10 s would never see five crash-loop restarts."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

BACKOFF_START_S = 0.5
BACKOFF_MAX_S = 5.0
RAN_LONG_S = 30.0   # a process that ran this long restarts at once


@dataclass
class RestartBudget:
    burst: int = 5
    window_s: float = 60.0          # 0: the budget counts over the whole run
    recent: deque = field(default_factory=deque)   # restart times within the window
    total: int = 0

    def _forget(self, now: float) -> None:
        if self.window_s > 0:
            while self.recent and now - self.recent[0] >= self.window_s:
                self.recent.popleft()

    def allow(self, now: float) -> bool:
        """Whether a process that exited at ``now`` may be started again."""
        self._forget(now)
        return len(self.recent) < self.burst

    def delay(self, now: float, ran_s: float) -> float:
        """Records a restart at ``now``; the back-off before it (doubling with the restarts
        within the window; none after a long run)."""
        self._forget(now)
        delay = 0.0 if ran_s > RAN_LONG_S else min(BACKOFF_MAX_S, BACKOFF_START_S * 2 ** len(self.recent))
        self.recent.append(now)
        self.total += 1
        return delay
