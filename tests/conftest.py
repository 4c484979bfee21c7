"""Test isolation for ROS 2 (as rclpy's own tests and ament's run_test_isolated do).

* one ROS domain id reserved per test process (``domain_coordinator``), so two
  ``./run test`` at once never see each other's nodes;
* discovery limited to localhost;
* a fresh ``rclpy.Context`` per test (fixture ``ros_context``), shut down at teardown.
"""

from __future__ import annotations

import os
import random

import pytest

_domain = None


def _selector():
    # Start at a random id so that parallel runs rarely probe the same ports.
    start = random.SystemRandom().randrange(100)
    state = {'i': 0}

    def select():
        v = (start + state['i']) % 100 + 1
        state['i'] += 1
        return v
    return select


def pytest_configure(config):
    global _domain
    from domain_coordinator import domain_id
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    os.environ.pop('ROS_STATIC_PEERS', None)
    os.environ.pop('ROS_LOCALHOST_ONLY', None)
    _domain = domain_id(selector=_selector())
    os.environ['ROS_DOMAIN_ID'] = str(_domain.__enter__())


def pytest_unconfigure(config):
    if _domain is not None:
        _domain.__exit__(None, None, None)


def pytest_report_header(config):
    return f"ROS_DOMAIN_ID={os.environ.get('ROS_DOMAIN_ID')} (reserved for this process), " \
           f"ROS_AUTOMATIC_DISCOVERY_RANGE={os.environ.get('ROS_AUTOMATIC_DISCOVERY_RANGE')}"


@pytest.fixture
def ros_context():
    """A fresh, initialised rclpy Context; shut down after the test."""
    import rclpy
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        yield ctx
    finally:
        rclpy.try_shutdown(context=ctx)
