"""Where a suite runs: a reserved ROS domain, localhost discovery, the ``up`` state file.

Every command that starts ROS (``./run demo``, ``bench``, ``up``, ``admit``,
``node``, ``replay`` when it publishes) runs on a ROS domain id of its own, as
the tests do: a domain is *reserved* by binding TCP port ``32768 + id`` (the
scheme of ``domain_coordinator``, so commands and test runs see each other's
reservations) for as long as the command runs, and discovery is limited to
this host (``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``).

``./run up`` writes where it runs (domain, namespace, process ids) to a small
JSON state file, :func:`state_path` (``.setup/up/<namespace>.json`` in the
project, or ``$INV_STATE_DIR/<namespace>.json``); ``./run admit`` and
``./run node`` read it to join that suite.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import socket
from pathlib import Path

# the port scheme of domain_coordinator (tests/conftest.py reserves through it): one source
from domain_coordinator.impl import PORT_BASE

__all__ = ['PORT_BASE', 'DomainBusy', 'DomainReservation', 'isolate_env', 'state_path',
           'write_state', 'read_state', 'remove_state', 'pid_alive', 'resolve_join',
           'domain_arg', 'domain_from_env']

#: Largest ROS domain id (FastDDS/Cyclone port arithmetic on Linux).
MAX_DOMAIN = 232


class DomainBusy(RuntimeError):
    """The domain asked for is reserved by another process."""


class DomainReservation:
    """A ROS domain id held for the lifetime of this object (context manager).

    The reservation is domain_coordinator's (a bound TCP port ``PORT_BASE + id``), so tests and
    commands see each other's; not its ``domain_id()`` itself, which cannot do what a command
    needs: reserve one *given* id and say it is busy (a fixed selector retries it 100 times and
    says "Failed to get a unique ROS domain ID"), or hand the held port to the program a
    launcher execs (its socket is private: :meth:`keep_across_exec`).

    Parameters
    ----------
    domain : int or None
        The domain to hold (0..232); ``None`` reserves a free one of 1..100,
        probed from a random start.
    """

    def __init__(self, domain: int | None = None) -> None:
        if domain is not None:
            if isinstance(domain, bool) or not isinstance(domain, int) \
                    or not 0 <= domain <= MAX_DOMAIN:
                raise ValueError(f'ROS domain id {domain!r} is not an integer in 0..{MAX_DOMAIN}')
        self.requested = domain
        self.domain: int | None = None
        self._sock: socket.socket | None = None

    def acquire(self) -> int:
        """Reserve the domain; its id. Raises DomainBusy (given id) or RuntimeError (none free)."""
        if self._sock is not None:
            return self.domain
        if self.requested is not None:
            candidates = [self.requested]
        else:
            start = random.SystemRandom().randrange(100)
            candidates = [(start + i) % 100 + 1 for i in range(100)]
        for d in candidates:
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            try:
                s.bind(('', PORT_BASE + d))
            except OSError:
                s.close()
                continue
            self._sock, self.domain = s, d
            return d
        if self.requested is not None:
            raise DomainBusy(f'ROS domain {self.requested} is reserved by another process on '
                             f'this host (a test run, a demo or another ./run up); choose '
                             'another with --domain N, or none to get a free one')
        raise RuntimeError('no free ROS domain id in 1..100 on this host')

    def keep_across_exec(self) -> None:
        """Let a program this process execs (os.exec*) hold the reservation for its life."""
        if self._sock is not None:
            self._sock.set_inheritable(True)

    def release(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> int:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def isolate_env(domain: int, env: dict | None = None) -> dict:
    """Set ROS_DOMAIN_ID and localhost-only discovery in ``env`` (default os.environ).

    ``INV_STATIC_PEERS`` (``"10.0.0.2;10.0.0.3"``), when set, is the one way out: those hosts
    are discovered by unicast as well (``ROS_STATIC_PEERS``), for a fleet across machines
    (docs/fleet.md section 7); a ``ROS_STATIC_PEERS`` inherited from the shell is dropped, so
    no command joins another host's graph unless asked to in the suite's own variable."""
    env = os.environ if env is None else env
    env['ROS_DOMAIN_ID'] = str(int(domain))
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    peers = env.get('INV_STATIC_PEERS', '').strip()
    if peers:
        env['ROS_STATIC_PEERS'] = peers
    else:
        env.pop('ROS_STATIC_PEERS', None)
    env.pop('ROS_LOCALHOST_ONLY', None)
    return env


def _state_dir() -> Path:
    d = os.environ.get('INV_STATE_DIR')
    return Path(d) if d else Path.cwd() / '.setup' / 'up'


def state_path(namespace: str = '/inverter') -> Path:
    """The state file of the ``./run up`` serving ``namespace``."""
    name = namespace.strip('/').replace('/', '_') or '_root'
    return _state_dir() / f'{name}.json'


def write_state(path: Path, state: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + f'.{os.getpid()}.tmp')
    tmp.write_text(json.dumps(state, indent=1) + '\n')
    os.replace(tmp, path)


def pid_alive(pid) -> bool:
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except PermissionError:       # alive, another user's
        return True
    except (ValueError, TypeError, OverflowError):
        return False
    return True


def read_state(path: Path) -> dict | None:
    """The state of a live ``up`` at ``path``; None when absent or its process is gone.

    Raises ValueError when the file exists but is not a state file.
    """
    try:
        text = path.read_text()
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise ValueError(f'cannot read {path}: {exc.strerror}') from None
    try:
        st = json.loads(text)
        domain, pid = st['domain'], st['pid']
        if not isinstance(domain, int) or not isinstance(pid, int) or \
                not isinstance(st.get('namespace'), str):
            raise TypeError
    except (ValueError, KeyError, TypeError):
        raise ValueError(f'{path} is not a ./run up state file (domain, namespace, pid)') \
            from None
    return st if pid_alive(pid) else None


def remove_state(path: Path, pid: int) -> None:
    """Remove ``path`` if it is still the state of process ``pid``."""
    try:
        if json.loads(path.read_text()).get('pid') == pid:
            path.unlink()
    except (OSError, ValueError, AttributeError):
        pass


def resolve_join(domain: int | None, namespace: str, state_file: str | None) -> tuple:
    """Where a client (admit, node) joins: (domain, namespace, source sentence).

    ``domain`` given wins; else the state file of ``up`` (``state_file`` or
    :func:`state_path` of ``namespace``); else ROS_DOMAIN_ID; else 0. Raises
    ValueError for an unreadable state file named explicitly.
    """
    if domain is not None:
        return domain, namespace, 'from --domain'
    path = Path(state_file) if state_file else state_path(namespace)
    st = read_state(path)
    if st is not None:
        return st['domain'], st['namespace'], f'from {path} (./run up, pid {st["pid"]})'
    if state_file:
        raise ValueError(f'{path}: no running ./run up recorded there')
    env = os.environ.get('ROS_DOMAIN_ID', '').strip()
    if env:
        try:
            return int(env), namespace, 'from ROS_DOMAIN_ID'
        except ValueError:
            raise ValueError(f'ROS_DOMAIN_ID={env!r} is not an integer') from None
    return 0, namespace, f'default (no ./run up state at {path}, ROS_DOMAIN_ID unset)'


def domain_arg(text: str) -> int:
    """argparse type of ``--domain N``: a ROS domain id 0..232 (else ArgumentTypeError)."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'{text!r} is not an integer') from None
    if not 0 <= v <= MAX_DOMAIN:
        raise argparse.ArgumentTypeError(f'{v} is not a ROS domain id (0..{MAX_DOMAIN})')
    return v


def domain_from_env(domain):
    """``domain`` (from --domain), else ``ROS_DOMAIN_ID``, else None (reserve a free one).

    Raises argparse.ArgumentTypeError (prefixed ``ROS_DOMAIN_ID:``) for a bad variable.
    """
    if domain is None and os.environ.get('ROS_DOMAIN_ID', '').strip():
        try:
            return domain_arg(os.environ['ROS_DOMAIN_ID'].strip())
        except argparse.ArgumentTypeError as exc:
            raise argparse.ArgumentTypeError(f'ROS_DOMAIN_ID: {exc}') from None
    return domain
