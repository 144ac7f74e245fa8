"""Progress of a long run: a tqdm bar on a terminal, periodic log lines otherwise (``mc.progress``)."""

from __future__ import annotations

import logging
import sys
import time

log = logging.getLogger("carx_jax.montecarlo")


class Progress:
    """Episodes done, episodes per second (counted from :meth:`start_rate`, after loading saved
    chunks and compiling) and the time left; before it, a log line says its rate includes compiling.
    ``mode``: auto (bar on a terminal, log lines otherwise), bar, log or off; ``clock``: seconds."""

    def __init__(self, total: int, mode: str = "auto", every_s: float = 10.0, stream=None, clock=time.perf_counter):
        self.total, self.every_s, self.clock = total, every_s, clock
        self.stream = stream if stream is not None else sys.stderr
        if mode == "auto":
            mode = "bar" if getattr(self.stream, "isatty", lambda: False)() else "log"
        self.mode = mode
        self.done, self.rate_done = 0, 0
        self.rated = False  # True once start_rate has run: until then the rate includes compiling
        self.t0 = self.t_rate = self.t_last = self.clock()
        self.bar = None

    def start_rate(self) -> None:
        """Count throughput from now on."""
        self.t_rate, self.rate_done, self.rated = self.clock(), self.done, True

    def _rate(self, now: float) -> float:
        return (self.done - self.rate_done) / max(now - self.t_rate, 1e-9)

    def update(self, n: int, label: str) -> None:
        self.done += n
        now = self.clock()
        if self.mode == "bar":
            self._bar(n, label)
        elif self.mode == "log" and (now - self.t_last >= self.every_s or self.done >= self.total):
            rate = self._rate(now)
            left = (self.total - self.done) / rate if rate > 0 else float("nan")
            since = "" if self.rated else " (so far, compilation included)"
            log.info(f"{label}: {self.done}/{self.total} episodes, {rate:,.0f} episodes/s{since}, {left:,.1f} s left")
            self.t_last = now

    def _bar(self, n: int, label: str) -> None:
        from tqdm import tqdm

        if self.bar is None:
            self.bar = tqdm(total=self.total, initial=self.done - n, file=self.stream, unit=" episodes",
                            unit_scale=True, dynamic_ncols=True, leave=True,
                            bar_format="{desc}: {n}/{total} episodes |{bar}| [{elapsed}<{remaining}, {rate_fmt}]")
        self.bar.set_description_str(label, refresh=False)
        self.bar.update(n)
        if self.done >= self.total:
            self.close()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


__all__ = ["Progress"]
