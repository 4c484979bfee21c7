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
    # a throw-away key set per test process (docs/security.md): every node started by a
    # test, in-process or as a subprocess, finds its keys here; tests sign with it
    global _keys_tmp
    import tempfile
    from inv_auth.keys import ENV_KEYS_DIR, ephemeral_keyset
    for var in ('INV_OPERATOR_KEY', 'INV_ADMISSION_KEY', 'INV_ADMISSION_PUB', 'INV_TRUSTED_DIR'):
        os.environ.pop(var, None)
    _keys_tmp = tempfile.mkdtemp(prefix='inv-test-keys-')
    ephemeral_keyset(_keys_tmp)
    os.environ[ENV_KEYS_DIR] = _keys_tmp


_keys_tmp = None


def pytest_unconfigure(config):
    if _keys_tmp is not None:
        import shutil
        shutil.rmtree(_keys_tmp, ignore_errors=True)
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


@pytest.fixture
def test_keys():
    """The test process's key set (``$INV_KEYS_DIR``): operator, dispatcher, admission keys."""
    from inv_bringup.suite import _keyset
    return _keyset(os.environ['INV_KEYS_DIR'])[0]
