"""The simulators' sample clock: one sample per timer tick, chunk by chunk, stamped from a base time."""

from __future__ import annotations

from typing import Any

from relloc_ros.core.types import NS_PER_S

__all__ = ["SampleClock"]


class SampleClock:
    """Mixin for a simulator node: ``_tick`` publishes sample ``published`` of the run's chunks.

    The node sets ``_p`` (parameters ``samples``, ``loop``, ``rate_hz``, ``start_stamp_ns``, ``wait_for_subscribers``),
    ``run`` (with ``chunk(k)``), ``_timer``, and calls :meth:`_start_clock`; it implements ``_ready()`` (enough
    subscribers) and ``_publish(chunk, i, n)`` (sample ``i`` of the chunk, ``n`` overall). The first sample waits
    for ``_ready()``; stamps start at ``start_stamp_ns`` (0: the node's clock at the first sample).
    """

    _p: Any
    run: Any

    def _start_clock(self) -> None:
        self.published = 0
        self.done = False
        self._chunk: Any = None
        self._base_ns: int | None = None

    def stamp_ns(self, n: int) -> int:
        """Stamp of sample ``n`` (ns)."""
        return int(self._base_ns) + int(round(n * NS_PER_S / float(self._p["rate_hz"])))

    def _tick(self) -> None:
        if self.done or (self.published == 0 and not self._ready()):
            return
        if self._base_ns is None:
            start = int(self._p["start_stamp_ns"])
            self._base_ns = start if start > 0 else self.get_clock().now().nanoseconds
        s = int(self._p["samples"])
        k, i = divmod(self.published, s)
        if i == 0:
            self._chunk = self.run.chunk(k)
        self._publish(self._chunk, i, self.published)
        self.published += 1
        if not self._p["loop"] and self.published >= s:
            self.done = True
            self._timer.cancel()
            self.get_logger().info(f"published {self.published} samples; done")
