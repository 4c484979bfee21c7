"""The ``main()`` of every node process, as demo_nodes_py writes it (rclpy imported lazily),
spinning the node on rclpy's EventsExecutor.

try / except (KeyboardInterrupt, ExternalShutdownException) / finally
destroy_node + try_shutdown. Start-up errors are one line each on stderr and
exit status 2, never a traceback: a refused configuration (ValueError: an
out-of-range, wrong-type or unknown parameter, a gain that does not
stabilise, ...) and any other error while the node is built. An error raised
while the context is already shutting down (rclpy's SIGINT handler can shut it
down while a message is being taken) is part of the shutdown, not a failure.
``--help`` (before ``--ros-args``) prints the node's parameters and exits 0.
"""

from __future__ import annotations

import sys

__all__ = ['run_node', 'help_text']

EXIT_OK, EXIT_CONFIG = 0, 2


def help_text(name: str, specs) -> str:
    """The ``--help`` text of node ``name``: usage and its parameters (from the specs)."""
    lines = [f'usage: ./run node {name} [--ros-args [-r __ns:=/NAMESPACE] [-p NAME:=VALUE]...]',
             '', f'Parameters of the {name} node (unknown names are refused):']
    for s in specs or ():
        rng = ''
        if s.min is not None and s.max is not None:
            rng = f', range [{s.min:g}, {s.max:g}]'
        ro = ', read-only' if s.read_only else ''
        unit = f' {s.unit}' if s.unit else ''
        lines.append(f'  {s.name} (default {s.default!r}{unit}{rng}{ro})')
        lines.append(f'      {s.text()}')
    return '\n'.join(lines)


def _wants_help(args) -> bool:
    argv = list(sys.argv[1:] if args is None else args)
    if '--ros-args' in argv:
        argv = argv[:argv.index('--ros-args')]
    return '--help' in argv or '-h' in argv


def _one_line(exc: BaseException) -> str:
    text = ' '.join(str(exc).split()) or type(exc).__name__
    return text if isinstance(exc, ValueError) else f'{type(exc).__name__}: {text}'


def run_node(factory, args=None, *, specs=None, name: str = 'node') -> int:
    """Create the node with ``factory()``, spin it until shutdown; the exit status.

    Parameters
    ----------
    factory : callable
        Builds the node (after ``rclpy.init``).
    args : list of str, optional
        Command-line arguments (default ``sys.argv``).
    specs : sequence of ParamSpec, optional
        The node's parameters, for ``--help``.
    name : str
        The node's name in ``./run node NAME``.
    """
    if _wants_help(args):
        print(help_text(name, specs))
        return EXIT_OK
    import rclpy
    from rclpy.executors import ExternalShutdownException

    try:
        rclpy.init(args=args)
    except Exception as exc:  # noqa: BLE001  bad --ros-args: one line, no traceback
        print(f'error: {name}: invalid ROS arguments: {_one_line(exc)}', file=sys.stderr,
              flush=True)
        return EXIT_CONFIG
    node = None
    executor = None
    try:
        try:
            node = factory()
        except (KeyboardInterrupt, ExternalShutdownException):
            return EXIT_OK
        except Exception as exc:  # noqa: BLE001  start-up error: one line, no traceback
            print(f'error: {name}: {_one_line(exc)}', file=sys.stderr, flush=True)
            return EXIT_CONFIG
        executor = _executor(node.context)
        executor.add_node(node)
        while rclpy.ok(context=node.context):
            executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RuntimeError:
        if rclpy.ok():
            raise
    finally:
        if executor is not None:
            executor.shutdown(timeout_sec=1.0)
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return EXIT_OK


def _executor(context):
    """rclpy's EventsExecutor where available: it handles ~3x the message rate of the
    SingleThreadedExecutor, which cannot keep a node up with a 1 kHz loop here."""
    try:
        from rclpy.experimental import EventsExecutor
        return EventsExecutor(context=context)
    except ImportError:          # pragma: no cover - older rclpy
        from rclpy.executors import SingleThreadedExecutor
        return SingleThreadedExecutor(context=context)
