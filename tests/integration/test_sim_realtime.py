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


@pytest.fixture
def sim_node(ros_context, monkeypatch):
    from inv_sim import sim_node as mod
    clock = _Clock()
    monkeypatch.setattr(mod.time, 'monotonic_ns', clock)
    node = mod.SimNode(context=ros_context, namespace='/simrt',
                       parameter_overrides=[rclpy.parameter.Parameter('mode', value='realtime')])
    truths = []
    orig = node._publish_truth
    node._publish_truth = lambda truth, cid: (truths.append((truth.step, cid)), orig(truth, cid))
    try:
        yield node, clock, truths
    finally:
        node.destroy_node()


def test_the_node_steps_on_time_waits_for_a_late_tick_and_holds_a_late_command(sim_node):
    node, clock, truths = sim_node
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
    # another namespace's statuses are not this suite's
    assert not [d for d in load_run(bag, '/other').diagnostics]
