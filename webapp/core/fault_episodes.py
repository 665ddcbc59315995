"""Fault transitions and episodes of the control loop: every transition kept for diagnosis,
and one event when an episode starts and one when it ends for the people watching."""

from __future__ import annotations

import re
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

_DIGITS = re.compile(r"\d+")
EPISODE_GAP_S = 1.0
"""A fault that comes back within this time continues its episode: operators and remote
monitors get one event when an episode starts and one, with its length, when it ends [s]."""


@dataclass
class _Episode:
    """One fault episode as the event log reports it."""

    text: str
    """The fault's text when the episode began."""
    start_ns: int
    cleared_ns: int | None = None
    """When the fault last went away (None while present) [ns]."""
    times: int = 1
    """How often the fault was raised within the episode."""


class FaultTracker:
    """Fed each step's fault texts (`track`); `log` holds (clock_ns, text, raised) of every
    transition, `on_fault(text, raised)` hears of each episode's start and end."""

    def __init__(self) -> None:
        self.log: deque[tuple[int, str, bool]] = deque(maxlen=1000)
        self.on_fault: Callable[[str, bool], None] | None = None
        self._keys: dict[str, str] = {}
        self._episodes: dict[str, _Episode] = {}
        self._texts: list[str] = []
        """The faults `track` saw last (unchanged: nothing to compare)."""

    def track(self, now_ns: int, faults: list[str]) -> None:
        """The step's faults: log raised and cleared ones (`log`, every transition; numbers such
        as ages don't make a fault new) and tell `on_fault` of episodes (`EPISODE_GAP_S`)."""
        if self._episodes:
            self._end_episodes(now_ns)
        if faults == self._texts:
            return  # the same texts as last step (most steps): same keys, no transition
        self._texts = faults
        keys = {_DIGITS.sub("#", f): f for f in faults}
        for key, text in keys.items():
            if key not in self._keys:
                self.log.append((now_ns, text, True))
                episode = self._episodes.get(key)
                if episode is None:
                    self._episodes[key] = _Episode(text, now_ns)
                    if self.on_fault is not None:
                        self.on_fault(text, True)
                else:
                    episode.cleared_ns = None
                    episode.times += 1
        for key, text in self._keys.items():
            if key not in keys:
                self.log.append((now_ns, text, False))
                self._episodes[key].cleared_ns = now_ns
        self._keys = keys

    def _end_episodes(self, now_ns: int) -> None:
        """Report the episodes whose fault has stayed away for `EPISODE_GAP_S`."""
        gap_ns = int(EPISODE_GAP_S * 1e9)
        for key, episode in list(self._episodes.items()):
            if episode.cleared_ns is None or now_ns - episode.cleared_ns < gap_ns:
                continue
            del self._episodes[key]
            if self.on_fault is not None:
                length_s = (episode.cleared_ns - episode.start_ns) * 1e-9
                times = f", {episode.times} times" if episode.times > 1 else ""
                self.on_fault(f"{episode.text} (for {length_s:.2f} s{times})", False)
