"""The thread that computes plan proofs ahead of time for a controller core (ROS-free)."""

from __future__ import annotations

import sys
import threading

__all__ = ['AnchorWorker']


class AnchorWorker:
    """Computes ``core.compute_anchors()`` in a thread of its own, when woken.

    It never blocks the measurement path: jobs are queued by the core (its ``on_job``
    calls :meth:`wake`) and the results handed back under the core's lock. While it
    computes, the interpreter's switch interval is lowered (to at most 0.2 ms; restored
    after) so that the measurement thread gets the GIL back within a fraction of a
    control period.

    Parameters
    ----------
    core : object with ``compute_anchors()``
        A :class:`~inv_control.controller.Controller`.
    logger : object with ``error(str, **kw)``
        Where a failed precomputation is reported (a ROS logger; throttled by keyword).
    """

    SWITCH_INTERVAL_S = 2e-4

    def __init__(self, core, logger) -> None:
        self._core = core
        self._log = logger
        self._event = threading.Event()
        self._stop = False
        self._thread = threading.Thread(target=self._loop, name='plan-precompute', daemon=True)
        self._thread.start()

    def wake(self) -> None:
        """Compute the queued jobs now."""
        self._event.set()

    def _loop(self) -> None:
        while not self._stop:
            self._event.wait(0.5)
            self._event.clear()
            if self._stop:
                break
            before = sys.getswitchinterval()
            sys.setswitchinterval(min(before, self.SWITCH_INTERVAL_S))
            try:
                self._core.compute_anchors()
            except Exception as exc:  # noqa: BLE001  never take the thread down
                self._log.error(f'plan precomputation failed: {exc!r}', throttle_duration_sec=1.0)
            finally:
                sys.setswitchinterval(before)

    def close(self) -> None:
        """Stop the thread (waits for a computation in progress, at most 5 s)."""
        self._stop = True
        self._event.set()
        self._thread.join(timeout=5.0)
