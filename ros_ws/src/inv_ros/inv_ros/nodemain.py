"""The ``main()`` of every node process, as demo_nodes_py writes it (rclpy imported lazily),
spinning the node on rclpy's EventsExecutor.

try / except (KeyboardInterrupt, ExternalShutdownException) / finally
destroy_node + try_shutdown; a refused configuration (ValueError) exits 2
with its reason; an error raised while the context is already shutting down
(rclpy's SIGINT handler can shut it down while a message is being taken) is
part of the shutdown, not a failure.
"""

from __future__ import annotations

import sys

__all__ = ['run_node']


def run_node(factory, args=None) -> int:
    """Create the node with ``factory()``, spin it until shutdown; the exit status."""
    import rclpy
    from rclpy.executors import ExternalShutdownException

    rclpy.init(args=args)
    node = None
    executor = None
    try:
        node = factory()
        executor = _executor(node.context)
        executor.add_node(node)
        while rclpy.ok(context=node.context):
            executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except ValueError as exc:
        print(f'error: {exc}', file=sys.stderr, flush=True)
        return 2
    except RuntimeError:
        if rclpy.ok():
            raise
    finally:
        if executor is not None:
            executor.shutdown(timeout_sec=1.0)
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


def _executor(context):
    """rclpy's EventsExecutor where available: it handles ~3x the message rate of the
    SingleThreadedExecutor, which cannot keep a node up with a 1 kHz loop here."""
    try:
        from rclpy.experimental import EventsExecutor
        return EventsExecutor(context=context)
    except ImportError:          # pragma: no cover - older rclpy
        from rclpy.executors import SingleThreadedExecutor
        return SingleThreadedExecutor(context=context)
