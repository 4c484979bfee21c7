"""Spin an rclpy executor in a background thread, with a bounded stop.

Used by the in-process runner and by the integration tests: the executor runs
in its own thread, ``stop()`` asks it to finish, shuts it down and joins the
thread with a timeout (never waits forever).
"""

from __future__ import annotations

import threading

__all__ = ['SpinThread']


class SpinThread:
    """Run ``executor.spin_once`` in a daemon thread until :meth:`stop`.

    Parameters
    ----------
    executor : rclpy.executors.Executor
        An executor whose nodes were created in a live context.
    period : float
        Upper bound of one ``spin_once`` wait, s; bounds the stop latency.
    """

    def __init__(self, executor, *, period: float = 0.05, name: str = 'inv-spin') -> None:
        self.executor = executor
        self._period = float(period)
        self._stop = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)

    def _run(self) -> None:
        try:
            while not self._stop.is_set() and self.executor.context.ok():
                self.executor.spin_once(timeout_sec=self._period)
        except BaseException as exc:  # reported by stop(); the thread must not die silently
            if not self._stop.is_set() and self.executor.context.ok():
                self._error = exc

    def start(self) -> 'SpinThread':
        self._thread.start()
        return self

    @property
    def error(self) -> BaseException | None:
        """The exception that ended the spin loop early, if any."""
        return self._error

    def stop(self, timeout: float = 5.0) -> bool:
        """Stop spinning, shut the executor down, join. True if the thread ended."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout)
        try:
            self.executor.shutdown(timeout_sec=timeout)
        except Exception:  # context may already be shut down
            pass
        return not self._thread.is_alive()

    def __enter__(self) -> 'SpinThread':
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
