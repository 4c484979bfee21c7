"""The last-resort guard of every node callback: log, refuse, keep the node alive.

A ROS callback that raises takes the executor thread, and with it the node,
down. :func:`guarded` wraps a callback so that an unexpected exception is
logged (throttled) and answered by ``fallback`` (a refusal with the reason:
a refused SetParametersResult, a refused service response, a refusal ack),
never propagated (anything but KeyboardInterrupt/SystemExit: a Rust panic in a
solver surfaces as pyo3's PanicException, a BaseException). While the node's context
is shutting down (Ctrl-C), an error or KeyboardInterrupt inside a callback is part of
the shutdown: it ends the callback quietly, with no log line and no traceback. Expected domain errors are still handled by the callbacks
themselves, with their own messages; this is the net under them.
"""

from __future__ import annotations

import functools

__all__ = ['guarded']


def guarded(node, what: str, callback, fallback=None):
    """``callback`` wrapped so that nothing raises out of it.

    Parameters
    ----------
    node : rclpy.node.Node
        Whose logger reports the error.
    what : str
        What the callback handles (for the log line), e.g. ``'setpoint'``.
    callback : callable
    fallback : callable, optional
        ``fallback(reason, *args)`` gives the callback's answer after an error
        (``reason`` is a sentence naming the exception); None returns None.
    """
    @functools.wraps(callback)
    def wrapper(*args):
        try:
            return callback(*args)
        except (KeyboardInterrupt, SystemExit, GeneratorExit):
            if _shutting_down(node):
                return None      # Ctrl-C landed inside a callback: the spin loop ends
            raise
        except BaseException as exc:  # noqa: BLE001  the last resort, by design: this
            # includes pyo3's PanicException (a BaseException), e.g. a Clarabel panic
            if _shutting_down(node):
                return None      # e.g. "publisher's context is invalid" during shutdown
            reason = f'internal error while handling a {what}: {type(exc).__name__}: {exc}'
            try:
                node.get_logger().error(f'{reason} (refused; the node stays up)',
                                        throttle_duration_sec=1.0)
            except Exception:  # noqa: BLE001  logging must not kill the node either
                pass
            if fallback is None:
                return None
            try:
                return fallback(reason, *args)
            except Exception:  # noqa: BLE001
                return None
    return wrapper


def _shutting_down(node) -> bool:
    """The node's context is shut down (SIGINT/SIGTERM or rclpy.shutdown in progress)."""
    try:
        return not node.context.ok()
    except Exception:  # noqa: BLE001  a node half torn down
        return True
