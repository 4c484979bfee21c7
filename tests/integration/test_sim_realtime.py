"""The simulator node in real time: its schedule through the node (a synthetic clock, the
callbacks called directly: deterministic), its /diagnostics recorded and read back per
namespace, and a real-time in-process suite whose counts add up. No durations asserted."""

from __future__ import annotations

import pytest
from waiting import wait_until

rclpy = pytest.importorskip('rclpy')

from inv_ros.cdr import COMMAND  # noqa: E402

TS_NS = 1_000_000


class _Clock:
    def __init__(self, t=10**12):
        self.t = t

    def __call__(self):
        return self.t


def _command(step, run_id, u=(12100.0, 0.0)):
    return COMMAND.encode(0, b'inverter', (step, run_id, u[0], u[1], 0.0, 0.0, 110.0, 0.0, 0.0),
                          'cert-x')


def _make_sim(ros_context, monkeypatch, **params):
    from inv_sim import sim_node as mod
    clock = _Clock()
    monkeypatch.setattr(mod.time, 'monotonic_ns', clock)
    node = mod.SimNode(context=ros_context, namespace='/simrt', parameter_overrides=[
        rclpy.parameter.Parameter(k, value=v) for k, v in dict(mode='realtime', **params).items()])
    truths, diags = [], []
    orig = node._publish_truth
    node._publish_truth = lambda truth: (truths.append((truth.step, truth.tag)), orig(truth))
    pub = node._pub_diag.publish
    node._pub_diag.publish = lambda arr: (diags.append(arr.status[0]), pub(arr))
    return node, clock, truths, diags


@pytest.fixture
def sim_node(ros_context, monkeypatch):
    """A real-time simulator of the default timing policy (wait) on a synthetic clock."""
    node, clock, truths, _diags = _make_sim(ros_context, monkeypatch)
    try:
        yield node, clock, truths
    finally:
        node.destroy_node()


@pytest.fixture
def hold_node(ros_context, monkeypatch):
    """The same with ``timing: hold`` (a late command's step takes the latest one)."""
    node, clock, truths, _diags = _make_sim(ros_context, monkeypatch, timing='hold')
    try:
        yield node, clock, truths
    finally:
        node.destroy_node()


def test_timing_hold_steps_on_time_waits_for_a_late_tick_and_holds_a_late_command(hold_node):
    assert hold_node[0].get_parameter('timing').value == "hold"
    node, clock, truths = hold_node
    rid = node.sim.run_id
    node._tick()                                  # starts the schedule; no command yet
    assert node.sim.step == 0 and not truths
    node._on_command(_command(0, rid))            # the controller answers step 0
    clock.t += TS_NS
    node._tick()                                  # tick: step 0 with its own command
    assert node.sim.step == 1 and truths == [(0, 'cert-x')]
    assert node.timing['on_time'] == 1
    # the next tick comes before the command for step 1, 0.3 ms after its measurement
    # (the previous step was taken late): the step waits, nothing applied
    clock.t += TS_NS - 700_000
    node._measured_ns = clock.t - 300_000
    node._tick()
    assert node.sim.step == 1 and node.timing['late'] == 0
    clock.t += 200_000
    node._on_command(_command(1, rid))            # its command: the step is taken now
    assert node.sim.step == 2 and node.timing['waited'] == 1
    assert truths[-1][0] == 1
    # no command for step 2 within a full period of its measurement: late, the command
    # of step 1 held
    clock.t += TS_NS + 1
    node._tick()
    assert node.sim.step == 3 and node.timing['late'] == 1
    # a command for another run, or for a step already past, takes no step
    node._on_command(_command(3, rid + 5))
    node._on_command(_command(1, rid))
    assert node.sim.step == 3


def test_timing_wait_is_the_default_and_every_step_applies_its_own_command(ros_context,
                                                                           monkeypatch):
    node, clock, truths, diags = _make_sim(ros_context, monkeypatch, command_timeout=0.5)
    try:
        assert node.get_parameter('timing').value == 'wait'
        rid = node.sim.run_id
        node._tick()                              # starts the run: the policy published
        assert diags and [kv.value for kv in diags[0].values if kv.key == 'timing'] == ['wait']
        node._on_command(_command(0, rid))
        clock.t += TS_NS
        node._tick()
        assert node.sim.step == 1 and truths == [(0, 'cert-x')]
        # the command of step 1 does not come: ten periods pass, no step is taken
        # (timing hold would take step 1 with the command of step 0)
        for _ in range(10):
            clock.t += TS_NS
            node._tick()
        assert node.sim.step == 1 and node.timing['late'] == 0 and len(truths) == 1
        assert node.schedule.lag_ns(clock.t) == 9 * TS_NS    # step 1 was due at +2 ms
        # it comes: the step is taken with it
        node._on_command(_command(1, rid))
        assert node.sim.step == 2 and truths[-1] == (1, 'cert-x')
        assert node.timing['waited'] == 1
        # no command at all: no step, and past command_timeout an ERROR on /diagnostics at once
        n = len(diags)
        clock.t += 400_000_000
        node._tick()
        assert len(diags) == n, [d.message for d in diags[n:]]
        clock.t += 200_000_000
        node._tick()
        assert node.sim.step == 2 and len(diags) == n + 1, (node.sim.step, len(diags) - n)
        err = diags[-1]
        assert _level(err) == 2, (_level(err), err.message)
        assert 'no command for' in err.message and 'no step taken' in err.message, err.message
        node._tick()
        assert len(diags) == n + 1, 'the ERROR is published once, not at every tick'
        # a command clears it (WARN: the 0.6 s stall was more than max_lag, real time lost),
        # then OK again
        node._on_command(_command(2, rid))
        node._publish_diagnostics()
        assert _level(diags[-1]) == 1 and 'max_lag' in diags[-1].message, diags[-1].message
        node._publish_diagnostics()
        assert _level(diags[-1]) == 0, diags[-1].message
    finally:
        node.destroy_node()


def _level(ds) -> int:
    lv = ds.level
    return lv[0] if isinstance(lv, (bytes, bytearray)) else int(lv)


def test_a_stalled_node_catches_up_each_step_with_its_own_command(sim_node):
    node, clock, truths = sim_node
    rid = node.sim.run_id
    node._tick()
    node._on_command(_command(0, rid))
    clock.t += TS_NS
    node._tick()                                  # step 0 on time
    clock.t += 30 * TS_NS                         # a 30 ms stall of the process
    node._on_command(_command(1, rid))            # the command of step 1 was waiting
    node._tick()                                  # -> step 1 (on time at this tick)
    for k in range(2, 40):                        # the controller answers each at once
        clock.t += 20_000
        node._on_command(_command(node.sim.step, rid))
    # 30 periods behind: caught up by steps taken as their commands arrived
    assert node.sim.step >= 31
    assert node.timing['late'] == 0 and node.timing['missed_periods'] == 0
    assert node.timing['waited'] >= 29
    assert [k for k, _ in truths] == list(range(node.sim.step))


def test_sim_diagnostics_are_recorded_and_load_run_keeps_each_namespaces_own(tmp_path):
    from inv_bag.bagdata import load_run
    from inv_bringup.suite import Suite, SuiteConfig
    bag = tmp_path / 'rt.mcap'
    cfg = SuiteConfig(mode='realtime', executor='events', record=str(bag),
                      grid={'kind': 'constant', 'vg': 110.0})
    with Suite(cfg) as s:
        assert wait_until(lambda: s.sim._pub_diag.get_subscription_count() > 0
                          and s.sim.schedule.running, 30.0)
        assert wait_until(lambda: s.recorder.counts().get('/diagnostics', 0) >= 3, 30.0)
        tm = s.sim.timing
        step = s.sim.sim.step
    # every step is one of the three kinds (none dropped at 1 kHz on this machine is not
    # asserted: a stall of the host may drop a backlog, and that is counted too)
    assert tm['on_time'] + tm['waited'] + tm['late'] <= step
    run = load_run(bag, s.namespace)
    mine = [d for d in run.diagnostics if d['name'] == f'{s.namespace}/sim: real time']
    assert mine, [d['name'] for d in run.diagnostics]
    v = mine[-1]['values']
    assert int(v['on_time']) + int(v['waited']) + int(v['late']) == int(v['steps'])
    assert float(v['period_s']) == pytest.approx(0.001)
    assert v['timing'] == 'wait' and float(v['lag_s']) >= 0.0, v     # the policy is in the bag
    # another namespace's statuses are not this suite's
    assert not [d for d in load_run(bag, '/other').diagnostics]


def test_a_delayed_simulator_applies_each_command_a_step_later_and_says_so(ros_context,
                                                                          monkeypatch):
    """control.delay 1 under timing wait: step k is still taken when the command for step k
    arrives, but what acts over it (its truth, its certificate id) is the command of k - 1;
    over step 0 the command at rest. The delay and the true plant are on /diagnostics."""
    node, clock, truths, diags = _make_sim(ros_context, monkeypatch, **{
        'control.delay': 1, 'plant.l': 0.0036, 'plant.r': 0.084})
    try:
        rid = node.sim.run_id
        node._tick()
        status = [d for d in diags if d.name.endswith('/sim: real time')][-1]
        assert {kv.key: kv.value for kv in status.values}['delay'] == '1'
        magnitudes = []
        for k in range(4):
            u = (12100.0 + 500.0 * k, 40.0 * k)
            magnitudes.append(u)
            node._on_command(COMMAND.encode(0, b'inverter', (k, rid, u[0], u[1], 0.0, 0.0,
                                                             110.0, 0.0, 0.0), f'cert-{k}'))
            clock.t += TS_NS
            node._tick()
        assert node.sim.step == 4 and node.timing['late'] == 0
        assert truths == [(0, None), (1, 'cert-0'), (2, 'cert-1'), (3, 'cert-2')], truths
        assert node.sim.pending[:2] == magnitudes[3]          # acts over step 4
        node._publish_plant()
        plant = diags[-1]
        assert plant.name == '/simrt/sim: plant', plant.name
        v = {kv.key: kv.value for kv in plant.values}
        assert (v['delay'], v['mode'], float(v['l_h']), float(v['r_ohm'])) == (
            '1', 'realtime', 0.0036, 0.084), v
    finally:
        node.destroy_node()


def test_a_delay_other_than_0_or_1_is_a_parameter_error(ros_context):
    from inv_sim.sim_node import SimNode
    with pytest.raises(Exception, match='control.delay'):
        SimNode(context=ros_context, namespace='/simbad', parameter_overrides=[
            rclpy.parameter.Parameter('control.delay', value=2)])
