"""The premise of docs/security.md §8: asking this ROS build for DDS Security fails closed.

With ``ROS_SECURITY_ENABLE=true`` under ``Enforce``, a node must never come up
unprotected: the PyPI wheels' Fast DDS (built without security) refuses to
create it; a build with security refuses the dummy credentials used here.
Either way no node is created. Runs in a subprocess (its own environment).
"""

from __future__ import annotations

import os
import subprocess
import sys

_PROBE = r'''
import rclpy
from rclpy.node import Node
try:
    rclpy.init()
    n = Node('security_probe')
    print('NODE CREATED')
    n.destroy_node()
except Exception as exc:
    print('REFUSED:', ' '.join(str(exc).split()))
finally:
    rclpy.try_shutdown()
'''

_FILES = ('identity_ca.cert.pem', 'cert.pem', 'key.pem', 'permissions_ca.cert.pem',
          'governance.p7s', 'permissions.p7s')


def _probe(keystore) -> str:
    env = {**os.environ, 'ROS_SECURITY_ENABLE': 'true', 'ROS_SECURITY_STRATEGY': 'Enforce',
           'ROS_SECURITY_KEYSTORE': str(keystore)}
    r = subprocess.run([sys.executable, '-c', _PROBE], capture_output=True, text=True, env=env,
                       timeout=120)
    return r.stdout + r.stderr


def test_missing_keystore_refuses_to_start(tmp_path):
    out = _probe(tmp_path / 'no-keystore')
    assert 'NODE CREATED' not in out
    assert 'SECURITY ERROR' in out


def test_dummy_credentials_never_give_an_unprotected_node(tmp_path):
    enclaves = tmp_path / 'ks' / 'enclaves'
    enclaves.mkdir(parents=True)
    for f in _FILES:
        (enclaves / f).write_text('not a real credential\n')
    out = _probe(tmp_path / 'ks')
    assert 'NODE CREATED' not in out
    assert 'REFUSED' in out
