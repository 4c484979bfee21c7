"""Issue 14 item 4: every safety-relevant parameter is read-only at run time (or refused by
the node's set-parameters callback), and the simulator's restart is off unless configured.

The classification is docs/security.md §7's table, written out here independently:
``READ_ONLY`` must refuse a set at run time through the running node (even to the value
it has: a read-only parameter refuses any set), and every parameter a node declares
settable must be one of ``SETTABLE`` (a new settable parameter fails this test until the
table says why it is safe). Making any safety parameter settable fails a test.
"""

from __future__ import annotations

import threading
from pathlib import Path

import pytest

rclpy = pytest.importorskip('rclpy')
from rclpy.parameter import Parameter  # noqa: E402

from inv_bringup.suite import Suite, SuiteConfig  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
FLEET = ROOT / 'ros_ws/src/inv_bringup/scenarios/fleet3.yaml'

PLANT = ('plant.r', 'plant.l', 'plant.omega', 'plant.vg_min', 'plant.vg_max', 'plant.u_min',
         'plant.u_max', 'ts')
NOISE = ('noise.p', 'noise.q', 'noise.vg')
#: node -> parameters that change what is safe (or who is trusted): read-only at run time
READ_ONLY = {
    'sim': PLANT + NOISE + ('mode', 'x0', 'run_id', 'allow_restart', 'noise.seed',
                            'noise.adversarial', 'wait_for', 'start_grace'),
    'controller': PLANT + NOISE + (
        'gain',                      # refused by the callback while allow_gain_parameter false
        'gain_lead_steps', 'hold_ref', 'pairing_token', 'grid.rate', 'grid.measurement_error',
        'allow_gain_parameter', 'keys_dir', 'admission_public_key_file',
        'setpoint_max_lateness', 'setpoint_state_file', 'use_sim_time'),
    'admission': PLANT + NOISE + (
        'gain', 'lead_steps', 'default_mode', 'fleet_reservations', 'max_abs_power', 'hold_ref',
        'controller_node', 'pairing_token', 'grid.rate', 'grid.measurement_error',
        'grid.recovery', 'keys_dir', 'trusted_keys_dir', 'signing_key_file', 'nonce_store_file',
        'request_window', 'max_clock_skew', 'require_signed_dry_run', 'dispatchers_dir',
        'use_sim_time'),
    'dispatcher': ('fleet_file', 'feeder', 'keys_dir', 'dispatcher_key_file', 'trusted_keys_dir',
                   'nonce_store_file', 'request_window', 'max_clock_skew', 'hold_before_commit'),
}
#: node -> parameters settable at run time (docs/security.md §7 says why each is safe)
SETTABLE = {
    'sim': {'stop_at_step', 'resend_period'} | {f'grid.{k}' for k in (
        'kind', 'vg', 'vg2', 'at_step', 'end_step', 'amplitude', 'frequency', 'sigma', 'seed',
        'period', 'hold', 'rate')},
    'controller': set(),
    'admission': {'max_measurement_age'},
    'dispatcher': {'call_timeout', 'max_measurement_age', 'bound', 'search_budget',
                   'prepare_timeout', 'commit_timeout', 'restore_timeout', 'commit_lead',
                   'switch_steps'},
}


def _specs():
    from inv_admission.admission_node import SPECS as A
    from inv_controller.controller_node import SPECS as C
    from inv_fleet.dispatcher_node import SPECS as D
    from inv_sim.sim_node import SPECS as S
    return {'sim': S, 'controller': C, 'admission': A, 'dispatcher': D}


def test_the_classification_covers_every_declared_parameter():
    for node, specs in _specs().items():
        names = {s.name for s in specs}
        ro = set(READ_ONLY[node]) - {'use_sim_time'}
        assert ro <= names, (node, ro - names)
        settable = {s.name for s in specs if not s.read_only}
        # controller gain: declared settable, refused by the callback (checked below)
        assert settable - {'gain'} == SETTABLE[node], (node, settable ^ SETTABLE[node])
        for s in specs:
            if s.name in ro and s.name != 'gain':
                assert s.read_only, (node, s.name)


def _refused(node, name) -> str:
    value = node.get_parameter(name).value
    res = node.set_parameters([Parameter(name, value=value)])[0]
    assert not res.successful, f'{node.get_name()}: {name} was set at run time'
    return res.reason


def test_read_only_parameters_refuse_a_set_at_run_time(ros_context):
    cfg = SuiteConfig(stop_at_step=0, allow_restart=False, allow_gain_parameter=False)
    with Suite(cfg, context=ros_context) as s:
        nodes = {'sim': s.sim, 'controller': s.controller, 'admission': s.admission}
        for key, node in nodes.items():
            for name in READ_ONLY[key]:
                assert _refused(node, name), (key, name)
        # the gain's refusal names its reason
        assert 'allow_gain_parameter' in _refused(s.controller, 'gain')
        # settable ones are settable (the test above is not vacuous)
        assert s.admission.set_parameters([Parameter('max_measurement_age',
                                                     value=1.0)])[0].successful
        # ~/restart with allow_restart false: refused, the run goes on
        from std_srvs.srv import Trigger
        run_id = s.sim.sim.run_id
        cli = s.operator.create_client(Trigger, '/inverter/sim/restart')
        assert cli.wait_for_service(timeout_sec=30.0)
        done = threading.Event()
        fut = cli.call_async(Trigger.Request())
        fut.add_done_callback(lambda _f: done.set())
        assert done.wait(30.0)
        assert not fut.result().success and 'allow_restart' in fut.result().message
        assert s.sim.sim.run_id == run_id


def test_dispatcher_read_only_parameters(ros_context):
    from inv_fleet.dispatcher_node import DispatcherNode
    node = DispatcherNode(context=ros_context, parameter_overrides=[
        Parameter('fleet_file', value=str(FLEET))])
    try:
        for name in READ_ONLY['dispatcher']:
            assert _refused(node, name)
        assert node.set_parameters([Parameter('call_timeout', value=1.0)])[0].successful
    finally:
        node.destroy_node()
