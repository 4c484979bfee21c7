"""A node process stops within the launchers' grace period whatever holds it: a teardown
stage that never ends is cut STOP_GRACE_S after it began, exit status 1, with every
thread's traceback on stderr naming where it was held (a SIGKILL after the grace period
would say nothing)."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import pytest

pytest.importorskip('rclpy')

STUCK = '''
import sys, time
import rclpy
from rclpy.node import Node
from inv_ros.nodemain import quiet_interrupts, serve


class Stuck(Node):
    def __init__(self):
        super().__init__('stuck_on_stop')
        print('ready', flush=True)

    def destroy_node(self):
        time.sleep(600)            # a teardown that never ends


stop = quiet_interrupts()
rclpy.init()
sys.exit(serve([('stuck', Stuck, 0)], stop))
'''


def test_a_node_held_in_its_teardown_exits_within_the_grace_period_naming_the_place():
    from inv_bringup.up import stop
    from inv_ros.nodemain import STOP_GRACE_S
    p = subprocess.Popen([sys.executable, '-c', STUCK], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == 'ready', p.stderr.read()
        t0 = time.monotonic()
        p.send_signal(signal.SIGINT)
        try:
            p.wait(STOP_GRACE_S + 4.0)       # the launchers give 10 s, then SIGKILL
        except subprocess.TimeoutExpired:
            pytest.fail(f'the node did not exit within {STOP_GRACE_S + 4.0:g} s of SIGINT')
        took = time.monotonic() - t0
        err = p.stderr.read()
    finally:
        if p.poll() is None:
            stop({'stuck': p}, timeout=1.0)
    assert p.returncode == 1, (p.returncode, err[-2000:])
    assert took >= STOP_GRACE_S - 0.5, took
    assert 'Timeout' in err and 'in destroy_node' in err, err[-2000:]
