"""The ``main()`` of every node process, as demo_nodes_py writes it (rclpy imported lazily).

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
    try:
        node = factory()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except ValueError as exc:
        print(f'error: {exc}', file=sys.stderr, flush=True)
        return 2
    except RuntimeError:
        if rclpy.ok():
            raise
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0
