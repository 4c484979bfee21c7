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

A node stops soon after its stop signal, inside the launchers' grace period (``up.stop``,
``fleet_up.stop_fleet``: 10 s before SIGKILL): from the moment the spin loop ends, a
watchdog (``faulthandler``, a C thread that needs no GIL, armed through the interpreter's
own finalization) writes every thread's traceback to stderr and exits with status 1 if one
stage of the teardown (the service thread, the executor, each node, the context) has not
ended ``STOP_GRACE_S`` after it began. A SIGKILL says nothing; this names the place
that held the process.
"""

from __future__ import annotations

import sys

from inv_ros.spin import SpinThread

__all__ = ['run_node', 'serve', 'quiet_interrupts', 'default_executor', 'help_text',
           'STOP_GRACE_S']

EXIT_OK, EXIT_CONFIG = 0, 2
#: Seconds one teardown stage may take before a forced exit (status 1, tracebacks on stderr).
STOP_GRACE_S = 5.0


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

    stop = quiet_interrupts()
    try:
        rclpy.init(args=args)
    except Exception as exc:  # noqa: BLE001  bad --ros-args: one line, no traceback
        print(f'error: {name}: invalid ROS arguments: {_one_line(exc)}', file=sys.stderr,
              flush=True)
        return EXIT_CONFIG
    return serve([(name, factory, 0)], stop)


def quiet_interrupts() -> dict:
    """Ctrl-C / SIGINT without a KeyboardInterrupt; call before ``rclpy.init``.

    Python's own SIGINT handler raises KeyboardInterrupt in the main thread at whatever
    bytecode it is running, also inside a callback (even at its first line, before any
    ``try`` there can catch it), where rclpy's executor logs it as a FATAL traceback.
    This handler only sets ``['stop']``; rclpy's handler, installed by ``rclpy.init``
    over it, still shuts the context down first and then calls it. :func:`serve` ends its
    loop on either.
    """
    import signal
    state = {'stop': False}

    def handler(_signum, _frame) -> None:
        state['stop'] = True
    signal.signal(signal.SIGINT, handler)
    return state


def serve(entries, stop=None) -> int:
    """Build the nodes of ``entries`` and spin them until shutdown; the exit status.

    Called after ``rclpy.init``; ends with ``rclpy.try_shutdown``. ``entries`` are
    ``(label, factory, thread)``: ``factory()`` builds the node (a failure is one line
    ``error: LABEL: ...`` on stderr and exit status 2, the nodes built so far destroyed);
    the nodes of thread 0 are spun by an EventsExecutor in the calling thread, those of
    thread 1 by another in a second thread (:class:`inv_ros.spin.SpinThread`). Ctrl-C,
    SIGINT or SIGTERM end it (exit 0), as does ``stop['stop']`` becoming true (see
    :func:`quiet_interrupts`); the nodes are destroyed in the order of ``entries``.
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException

    stop = stop if stop is not None else {}
    made: list = []                      # (thread, node) in creation order
    loop = spin = None
    try:
        for label, factory, thread in entries:
            try:
                made.append((int(thread), factory()))
            except (KeyboardInterrupt, ExternalShutdownException):
                return EXIT_OK
            except Exception as exc:  # noqa: BLE001  start-up error: one line, no traceback
                if stop.get('stop') or not rclpy.ok():
                    return EXIT_OK     # Ctrl-C while starting: the context went away
                print(f'error: {label}: {_one_line(exc)}', file=sys.stderr, flush=True)
                return EXIT_CONFIG
        ctx = made[0][1].context
        groups = [[n for t, n in made if t == g] for g in (0, 1)]
        groups = [g for g in groups if g]     # an executor with no node would spin idle
        loop = default_executor(ctx)
        for node in groups[0]:
            loop.add_node(node)
        if len(groups) > 1:
            service = default_executor(ctx)
            for node in groups[1]:
                service.add_node(node)
            spin = SpinThread(service, period=0.1, name='inv-service').start()
        while rclpy.ok(context=ctx) and not stop.get('stop'):
            loop.spin_once(timeout_sec=0.1)
            if spin is not None and spin.error is not None:
                raise spin.error
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RuntimeError:
        if rclpy.ok():
            raise
    finally:
        # re-armed before each stage of the teardown: a stage that hangs is caught and named
        # STOP_GRACE_S after it began, a slow but progressing teardown (a CPU-starved
        # machine: seen at load 7 on 2 cores with a fleet of 17 processes) is not
        _arm_stop_watchdog()
        if spin is not None:
            spin.stop(timeout=2.0)
        _arm_stop_watchdog()
        if loop is not None:
            loop.shutdown(timeout_sec=1.0)
        for _thread, node in made:
            _arm_stop_watchdog()
            try:
                node.destroy_node()
            except Exception:  # noqa: BLE001  tearing down after a shutdown
                pass
        _arm_stop_watchdog()
        rclpy.try_shutdown()
    return EXIT_OK


def _arm_stop_watchdog() -> None:
    """Exit (status 1, every thread's traceback on stderr) ``STOP_GRACE_S`` from now unless
    the process is gone by then (module docstring)."""
    import faulthandler
    try:
        faulthandler.dump_traceback_later(STOP_GRACE_S, exit=True, file=sys.stderr)
    except (ValueError, OSError, AttributeError):   # no usable stderr: nothing to arm
        pass


def default_executor(context):
    """rclpy's EventsExecutor where available: it handles ~3x the message rate of the
    SingleThreadedExecutor, which cannot keep a node up with a 1 kHz loop here."""
    try:
        from rclpy.experimental import EventsExecutor
        return EventsExecutor(context=context)
    except ImportError:          # pragma: no cover - older rclpy
        from rclpy.executors import SingleThreadedExecutor
        return SingleThreadedExecutor(context=context)
