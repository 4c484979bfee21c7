"""A fleet across hosts: ``./run up --fleet``'s processes placed on the hosts of a testbed.

The processes are exactly those of :func:`inv_bringup.fleet_up.fleet_commands` (one per
inverter, its nodes composed, or one per node; the dispatcher; the one recorder). Host 0
runs the dispatcher and the recorder (the operator's side); the inverters are dealt round
robin over hosts 1..n-1 (:func:`place`). Each process runs in its host's network namespace
with :func:`inv_bringup.netns.host_env`: DDS over UDPv4 only, unicast discovery to the other
hosts' addresses. The operator reaches the fleet with ``./run admit --fleet`` started in
host 0 (:func:`admit_argv`), as a user on the dispatcher's machine would.

Every namespace has a network stack of its own and only its testbed's bridge: no other ROS
graph of this machine can reach these processes, so the domain reservation of a single-host
run (a TCP port in the root namespace) is not needed here; the caller still passes one
reserved domain so that a run on the real network of several machines reads the same.
"""

from __future__ import annotations

import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from inv_bringup.fleet_up import stop_fleet
from inv_bringup.netns import Testbed, host_env
from inv_core.waiting import wait_until

__all__ = ['place', 'start_on_hosts', 'stop_on_hosts', 'admit_argv', 'admit_on', 'parse_answer',
           'FleetAnswer', 'peers_of']

def place(keys, n_hosts: int) -> dict:
    """Process key -> host index: dispatcher, recorder and view on host 0, every inverter
    (``inv1`` or ``inv1/sim`` ...: all of one inverter's processes together) round robin on
    hosts 1..n_hosts-1."""
    if n_hosts < 2:
        raise ValueError(f'a fleet across hosts needs at least 2 hosts, got {n_hosts}')
    out, inverters = {}, []
    for k in keys:
        inv = k.split('/', 1)[0]
        if k in ('dispatcher', 'recorder', 'view'):
            out[k] = 0
            continue
        if inv not in inverters:
            inverters.append(inv)
        out[k] = 1 + inverters.index(inv) % (n_hosts - 1)
    return out


def peers_of(tb: Testbed, i: int) -> list[str]:
    """The addresses host ``i`` discovers by unicast: every other host's."""
    return [a for j, a in enumerate(tb.addresses()) if j != i]


def start_on_hosts(tb: Testbed, cmds: dict, domain: int, *, record_path=None,
                   timeout: float = 60.0, log_dir=None) -> dict:
    """Start every process of ``cmds`` on its host (:func:`place`); the recorder first and the
    others once its bag exists. Key -> Popen; stops what it started and raises RuntimeError
    when a process ends during start-up. ``log_dir``: each process's stdout and stderr go to
    ``<log_dir>/<key>.log`` (else inherited)."""
    where = place(cmds, tb.n)
    procs = {}

    def launch(k):
        out = None
        if log_dir is not None:
            out = open(Path(log_dir) / (k.replace('/', '_') + '.log'), 'wb')
        env = host_env(domain, peers_of(tb, where[k]))
        procs[k] = tb.popen(where[k], cmds[k], env=env, stdout=out, stderr=subprocess.STDOUT
                            if out else None, start_new_session=True)
        if out is not None:
            out.close()

    try:
        if 'recorder' in cmds:
            launch('recorder')
            if record_path is not None:
                wait_until(lambda: Path(record_path).exists()
                           or procs['recorder'].poll() is not None, timeout)
                if not Path(record_path).exists():
                    raise RuntimeError(f'the recorder did not open {record_path} within '
                                       f'{timeout:g} s (exit {procs["recorder"].poll()})')
        for k in cmds:
            if k != 'recorder':
                launch(k)
    except BaseException:
        stop_fleet(procs)
        raise
    return procs


def stop_on_hosts(procs: dict, timeout: float = 20.0) -> dict:
    """Stop in the fleet's order (simulators first, recorder last); key -> exit code."""
    return stop_fleet(procs, timeout)


_SHARE = re.compile(r'^\s+(\S+)\s+\S+\s+\S+\s+\S+\s+\S+\s+\S+\s+(committed|certified) '
                    r'\(([^,]+), step (-?\d+)')


_CURRENT = re.compile(r'current total \[(-?[\d.]+), (-?[\d.]+)\]')


def admit_argv(domain: int, p: float, q: float, *, dry_run: bool = False,
               timeout: float = 30.0, extra=()) -> list[str]:
    """``./run admit --fleet`` for the fleet on ``domain`` (run it in host 0)."""
    argv = [sys.executable, '-m', 'inv_bringup.admit', '--fleet', '--p', repr(float(p)),
            '--q', repr(float(q)), '--domain', str(int(domain)), '--timeout', f'{timeout:g}',
            *extra]
    if dry_run:
        argv.append('--dry-run')
    return argv


@dataclass
class FleetAnswer:
    """What ``./run admit --fleet`` said: exit status (0 committed or certified, 1 not,
    2 error), its verdict line, the shares it named (inverter -> (certificate id, switch
    step)) and its full output."""

    status: int
    verdict: str
    shares: dict
    stdout: str
    stderr: str
    current: tuple | None = None      # the fleet's measured total it decided from (W, var)

    @property
    def committed(self) -> bool:
        return self.status == 0 and self.verdict.startswith('COMMITTED')


def parse_answer(status: int, stdout: str, stderr: str) -> FleetAnswer:
    """The :class:`FleetAnswer` of an ``admit --fleet`` run's output."""
    verdict, shares, current = '', {}, None
    for line in stdout.splitlines():
        c = _CURRENT.search(line)
        if c and current is None:
            current = (float(c.group(1)), float(c.group(2)))
        if line.split(':', 1)[0] in ('COMMITTED at every inverter', 'ACHIEVABLE (dry run',
                                     'NOT ACHIEVABLE', 'NOT APPLIED', 'REFUSED') \
                or line.startswith(('COMMITTED', 'ACHIEVABLE', 'NOT ', 'REFUSED')):
            verdict = verdict or line.strip()
        m = _SHARE.match(line)
        if m:
            shares[m.group(1)] = (m.group(3), int(m.group(4)))
    return FleetAnswer(status, verdict, shares, stdout, stderr, current)


def admit_on(tb: Testbed, host: int, domain: int, p: float, q: float, *, dry_run=False,
             timeout: float = 30.0, extra=()) -> FleetAnswer:
    """Run :func:`admit_argv` in ``host``; what it answered."""
    env = host_env(domain, peers_of(tb, host))
    r = subprocess.run(tb.argv(host, admit_argv(domain, p, q, dry_run=dry_run,
                                                timeout=timeout, extra=extra)),
                       env=env, capture_output=True, text=True, timeout=timeout + 60)
    return parse_answer(r.returncode, r.stdout, r.stderr)
