"""./run bench hosts: a fleet across three network namespaces, every fault (docs/fleet.md §7).

Runs the full fault sequence of tests/integration/test_fleet_hosts.py (the commit across
hosts; host 2's link cut before a request and between PREPARE and COMMIT; an inverter killed
and restarted; loss from a token bucket; the dispatcher killed in the hold and restarted) and
prints what the test prints: the discovery time, each fault's answer, the skew of every
commit across the hosts. Needs root (ip netns). ``./run test`` runs only the commit and the
cut between the phases (the test's ``every_fault=False`` case).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog='./run bench hosts', description=__doc__.splitlines()[0])
    ap.parse_args(argv)
    print(f'load average at start: {os.getloadavg()}', flush=True)
    code = pytest.main(['-p', 'no:cacheprovider', '-m', 'bench', '-s', '-q', '--rootdir',
                        str(ROOT), str(ROOT / 'tests' / 'integration' / 'test_fleet_hosts.py')])
    print(f'load average at end: {os.getloadavg()}', flush=True)
    return int(code)


if __name__ == '__main__':
    sys.exit(main())
