"""Hosts on one machine: Linux network namespaces joined by a bridge (ROS-free).

A :class:`Testbed` makes ``n`` network namespaces, each with its own address on a private
subnet, joined by veth pairs to one bridge in the root namespace, so the processes started in
them (:meth:`Testbed.popen`) talk to each other only over IP, as separate hosts would: DDS
then uses UDP between them (:func:`host_env` switches shared memory off, since ``/dev/shm``
is the same file system in every namespace). The root namespace gets no address on the
bridge: no route of this machine changes and no traffic leaves the bridge.

Everything a testbed makes is named ``iv<pid>...`` after the process that made it, so the
next run finds what a killed run left (:func:`remove_stale`: namespaces and links whose
owner no longer runs) and removes it. Needs root (``ip netns``), which :func:`available`
checks. Used by the multi-host tests and ``./run bench hosts``.
"""

from __future__ import annotations

import os
import re
import subprocess
from dataclasses import dataclass, field

__all__ = ['NetnsError', 'Testbed', 'available', 'host_env', 'remove_stale']

#: The private subnet of every testbed (each testbed's bridge is its own L2 segment, and
#: the root namespace has no address on it, so two testbeds with the same addresses
#: do not see each other).
SUBNET = '10.231.0'

_NAME = re.compile(r'^iv(\d+)([a-z])(\d+)$')


class NetnsError(RuntimeError):
    """An ``ip`` command failed (the message has the command and its stderr)."""


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    r = subprocess.run(('ip',) + args, capture_output=True, text=True, timeout=30)
    if check and r.returncode != 0:
        raise NetnsError(f"'ip {' '.join(args)}' failed: {r.stderr.strip() or r.returncode}")
    return r


def available() -> str | None:
    """None when this process may make namespaces; else why not (one line)."""
    if os.geteuid() != 0:
        return 'network namespaces need root (ip netns add)'
    try:
        r = _ip('netns', 'list', check=False)
    except (OSError, subprocess.SubprocessError) as e:
        return f'ip netns is not usable: {e}'
    return None if r.returncode == 0 else f'ip netns list failed: {r.stderr.strip()}'


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale() -> list[str]:
    """Remove the namespaces and links of testbeds whose owner process is gone; their names."""
    gone = []
    for line in _ip('netns', 'list', check=False).stdout.splitlines():
        name = line.split()[0] if line.split() else ''
        m = _NAME.match(name)
        if m and not _alive(int(m.group(1))):
            _ip('netns', 'del', name, check=False)
            gone.append(name)
    for line in _ip('-o', 'link', 'show', check=False).stdout.splitlines():
        parts = line.split(':')
        if len(parts) < 2:
            continue
        name = parts[1].strip().split('@')[0]
        m = _NAME.match(name)
        if m and not _alive(int(m.group(1))):
            _ip('link', 'del', name, check=False)
            gone.append(name)
    return gone


@dataclass
class Testbed:
    """``n`` namespaces ``iv<pid>h<i>`` at ``10.231.0.<i+1>/24`` on bridge ``iv<pid>b0``.

    A context manager: :meth:`up` on entry, :meth:`down` on exit (also when the body
    raises). :meth:`cut` and :meth:`restore` take one host's link down and up.
    """

    n: int = 3
    owner: int = field(default_factory=os.getpid)
    made: list = field(default_factory=list)

    def __post_init__(self) -> None:
        if not isinstance(self.n, int) or not 1 <= self.n <= 200:
            raise ValueError(f'a testbed has 1..200 hosts, got {self.n!r}')

    @property
    def bridge(self) -> str:
        return f'iv{self.owner}b0'

    def namespace(self, i: int) -> str:
        return f'iv{self.owner}h{i}'

    def address(self, i: int) -> str:
        return f'{SUBNET}.{i + 1}'

    def addresses(self) -> list[str]:
        return [self.address(i) for i in range(self.n)]

    def _veth(self, i: int) -> tuple[str, str]:
        return f'iv{self.owner}v{i}', f'iv{self.owner}p{i}'

    def veth(self, i: int) -> str:
        """The bridge side of host ``i``'s link (for tc: what leaves the bridge to host i)."""
        return self._veth(i)[0]

    def up(self) -> 'Testbed':
        remove_stale()
        try:
            _ip('link', 'add', self.bridge, 'type', 'bridge')
            self.made.append(('link', self.bridge))
            _ip('link', 'set', self.bridge, 'up')
            for i in range(self.n):
                ns = self.namespace(i)
                outer, inner = self._veth(i)
                _ip('netns', 'add', ns)
                self.made.append(('netns', ns))
                _ip('link', 'add', outer, 'type', 'veth', 'peer', 'name', inner)
                self.made.append(('link', outer))
                _ip('link', 'set', outer, 'master', self.bridge)
                _ip('link', 'set', outer, 'up')
                _ip('link', 'set', inner, 'netns', ns)
                _ip('-n', ns, 'addr', 'add', f'{self.address(i)}/24', 'dev', inner)
                _ip('-n', ns, 'link', 'set', inner, 'up')
                _ip('-n', ns, 'link', 'set', 'lo', 'up')
                # multicast stays on the bridge's segment (SPDP to 239.255.0.1 if asked for)
                _ip('-n', ns, 'route', 'add', '224.0.0.0/4', 'dev', inner, check=False)
        except Exception:
            self.down()
            raise
        return self

    def down(self) -> None:
        """Remove everything this testbed made (idempotent)."""
        for kind, name in reversed(self.made):
            _ip(kind, 'del', name, check=False)
        self.made.clear()

    def cut(self, i: int) -> None:
        """Take host ``i``'s link down (its processes keep running, no packet passes)."""
        _ip('link', 'set', self._veth(i)[0], 'down')

    def restore(self, i: int) -> None:
        """Bring host ``i``'s link back up."""
        _ip('link', 'set', self._veth(i)[0], 'up')

    def argv(self, i: int, argv) -> list[str]:
        """``argv`` run inside host ``i``'s namespace."""
        return ['ip', 'netns', 'exec', self.namespace(i)] + list(argv)

    def popen(self, i: int, argv, **kw) -> subprocess.Popen:
        """Start ``argv`` in host ``i`` (keyword arguments go to :class:`subprocess.Popen`)."""
        return subprocess.Popen(self.argv(i, argv), **kw)

    def __enter__(self) -> 'Testbed':
        return self.up()

    def __exit__(self, *exc) -> None:
        self.down()


def host_env(domain: int, peers, env: dict | None = None) -> dict:
    """The ROS environment of a process on one testbed host: domain ``domain``, DDS over
    UDPv4 only (no shared memory: ``/dev/shm`` is shared by every namespace, and a
    shared-memory locator would let two "hosts" talk past the network), unicast discovery to
    ``peers`` (``ROS_STATIC_PEERS``) and none beyond (``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``:
    the same host and the listed peers, as ROS 2's discovery table says)."""
    env = dict(os.environ if env is None else env)
    env['ROS_DOMAIN_ID'] = str(int(domain))
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env['ROS_STATIC_PEERS'] = ';'.join(peers)
    env['INV_STATIC_PEERS'] = env['ROS_STATIC_PEERS']   # kept by isolation.isolate_env
    env['FASTDDS_BUILTIN_TRANSPORTS'] = 'UDPv4'
    env.pop('ROS_LOCALHOST_ONLY', None)
    return env
