"""Recorder node: in-process burst (recorded == published), and as a process stopped by
SIGINT / SIGTERM (complete file, every message published before the signal) or SIGKILL
(truncated file, refused by open_bag, recovered by recover)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest
from waiting import wait_until, wait_while_progressing

rclpy = pytest.importorskip('rclpy')
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from rclpy.serialization import deserialize_message  # noqa: E402

from inv_bag import integrity, split_bag  # noqa: E402
from inv_bag.recorder_node import Recorder  # noqa: E402
from inv_ros.spin import SpinThread  # noqa: E402
from inv_interfaces.msg import Command, Measurement, VoltageTruth  # noqa: E402

WAIT_S = 15.0
N_STEPS = 1700   # x 3 topics = 5100 messages
TOPICS = {
    '/inverter/measurement': ('inv_interfaces/msg/Measurement', Measurement),
    '/inverter/command': ('inv_interfaces/msg/Command', Command),
    '/inverter/truth': ('inv_interfaces/msg/VoltageTruth', VoltageTruth),
}


def _executors():
    out = [pytest.param(SingleThreadedExecutor, id='single')]
    try:
        from rclpy.experimental import EventsExecutor
    except ImportError:  # pragma: no cover
        return out
    out.append(pytest.param(EventsExecutor, id='events'))
    return out


def _wait(predicate, timeout=WAIT_S, period=0.01) -> bool:
    return wait_until(predicate, timeout, period)


def _steps(path, topic, msg_class):
    with integrity.open_bag(path) as bag:
        return [deserialize_message(data, msg_class).step
                for _t, _ty, _lt, _pt, data in bag.messages([topic])]


@pytest.mark.parametrize('split', [{}, {'max_bag_size': 16_384, 'chunk_size': 4096},
                                   {'max_bag_duration': 0.05}],
                         ids=['one-file', 'split-by-size', 'split-by-duration'])
@pytest.mark.parametrize('executor_class', _executors())
def test_in_process_burst_is_recorded_completely(ros_context, tmp_path, executor_class, split):
    """A lockstep-like source (measurement, command, truth per step) bursting on the
    recorder's executor: recorded == published on every topic, in order, no duplicates,
    also across the files of a split recording (each a complete bag)."""
    out = tmp_path / 'burst.mcap'
    events = executor_class is not SingleThreadedExecutor
    recorder = Recorder(context=ros_context, output=str(out), flush_period=0.2,
                        source_timestamps=not events,  # rclpy jazzy EventsExecutor bug
                        topics=[(t, ty) for t, (ty, _c) in TOPICS.items()], **split)
    source = rclpy.create_node('burst_source', context=ros_context)
    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                     reliability=ReliabilityPolicy.RELIABLE)
    pubs = {t: source.create_publisher(c, t, qos) for t, (_ty, c) in TOPICS.items()}
    state = {'k': 0, 't0': None}
    in_flight_max = 400   # below the recorder's queue depth (1000)

    def burst():  # up to 20 steps per tick while the recorder keeps up
        if state['k'] >= N_STEPS:
            return
        done = recorder.counts()['/inverter/measurement']
        if state['t0'] is None:
            state['t0'] = time.perf_counter()
        for _ in range(20):
            k = state['k']
            if k >= N_STEPS or k - done >= in_flight_max:
                break
            stamp = source.get_clock().now().to_msg()
            m = Measurement(step=k, p=float(k))
            m.header.stamp = stamp
            c = Command(step=k, u_p=2.0 * k)
            c.header.stamp = stamp
            v = VoltageTruth(step=k, u_mag=float(k))
            v.header.stamp = stamp
            pubs['/inverter/measurement'].publish(m)
            pubs['/inverter/command'].publish(c)
            pubs['/inverter/truth'].publish(v)
            state['k'] = k + 1

    state['go'] = False

    def tick():
        if state['go']:
            burst()

    source.create_timer(0.0005, tick)   # before add_node: EventsExecutor sees it
    executor = executor_class(context=ros_context)
    executor.add_node(recorder)
    executor.add_node(source)
    spin = SpinThread(executor).start()
    try:
        assert _wait(lambda: all(p.get_subscription_count() >= 1 for p in pubs.values())
                     and len(recorder.matched_publishers()) == len(pubs)
                     and all(n >= 1 for n in recorder.matched_publishers().values())), \
            ('recorder never matched the publishers', recorder.matched_publishers())
        state['go'] = True
        total = N_STEPS * len(TOPICS)
        # the recorder's speed is the machine's (a split every 0.05 s under load is slow):
        # fail when it stops making progress, not at a fixed time
        assert wait_while_progressing(
            lambda: recorder.message_count >= total or spin.error is not None,
            lambda: recorder.message_count, stall=WAIT_S), \
            f'recorded {recorder.counts()} of {N_STEPS} per topic (no progress for {WAIT_S:g} s)'
        assert spin.error is None, repr(spin.error)
        elapsed = time.perf_counter() - state['t0']
    finally:
        assert spin.stop(), 'executor thread did not stop'
        counts = recorder.close()
        source.destroy_node()
        recorder.destroy_node()
    rate = total / elapsed
    print(f'\n[{executor_class.__name__}] recorded {sum(counts.values())} / published '
          f'{total} messages in {elapsed:.2f} s: {rate:.0f} msg/s')
    assert counts == {t: N_STEPS for t in TOPICS}
    files = recorder.files
    if split:     # rosbag2 layout: <output without .mcap>/<name>_<n>.mcap
        assert recorder.path == tmp_path / 'burst' and len(files) >= 2
        assert files == split_bag.bag_files(tmp_path / 'burst')
        assert [f.name for f in files] == [f'burst_{i}.mcap' for i in range(len(files))]
    else:
        assert files == [out]
    from rosbags.highlevel import AnyReader
    steps = {t: [] for t in TOPICS}
    n_checked = 0
    for f in files:
        check = integrity.check_bag(f)
        assert check.complete, check.reason
        n_checked += check.message_count
        for topic, (_ty, cls) in TOPICS.items():
            steps[topic] += _steps(f, topic, cls)
        with AnyReader([f]) as reader:          # an independent reader opens each file
            assert {c.topic for c in reader.connections} == set(TOPICS)
            assert sum(c.msgcount for c in reader.connections) == check.message_count
        with integrity.open_bag(f) as bag:   # log_time (node clock) >= publish_time (source stamp)
            for _t, _ty, log, pub, _d in bag.messages(['/inverter/command']):
                assert 0 < pub <= log
    assert n_checked == total
    for topic in TOPICS:
        assert steps[topic] == list(range(N_STEPS)), f'{topic}: lost or doubled at a split'


def test_recorder_refuses_bad_parameters(ros_context, tmp_path):
    from rclpy.exceptions import InvalidParameterValueException
    # out of the descriptor's range: refused by rclpy, naming the parameter
    with pytest.raises((ValueError, InvalidParameterValueException), match='qos_depth'):
        Recorder(context=ros_context, output=str(tmp_path / 'x.mcap'), qos_depth=0,
                 topics=['/a:std_msgs/msg/String'])
    with pytest.raises(ValueError, match='absolute'):
        Recorder(context=ros_context, output=str(tmp_path / 'y.mcap'),
                 topics=['relative:std_msgs/msg/String'], node_name='recorder2')
    with pytest.raises(ValueError, match='max_bag_size'):
        Recorder(context=ros_context, output=str(tmp_path / 'z.mcap'), max_bag_size=100,
                 topics=['/a:std_msgs/msg/String'], node_name='recorder3')
    with pytest.raises((ValueError, InvalidParameterValueException), match='max_bag_duration'):
        Recorder(context=ros_context, output=str(tmp_path / 'w.mcap'), max_bag_duration=-1.0,
                 topics=['/a:std_msgs/msg/String'], node_name='recorder4')
    assert not list(tmp_path.iterdir()), 'a refused recorder must not create files'


def test_topic_without_type_is_discovered_from_the_graph(ros_context, tmp_path):
    out = tmp_path / 'disc.mcap'
    recorder = Recorder(context=ros_context, output=str(out), topics=['/disc/measurement'],
                        discovery_period=0.05)
    source = rclpy.create_node('disc_source', context=ros_context)
    pub = source.create_publisher(Measurement, '/disc/measurement', 100)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(recorder)
    executor.add_node(source)
    spin = SpinThread(executor).start()
    try:
        assert _wait(lambda: pub.get_subscription_count() >= 1
                     and recorder.matched_publishers().get('/disc/measurement', 0) >= 1), \
            ('type never discovered', recorder.matched_publishers())
        for k in range(50):
            pub.publish(Measurement(step=k))
        assert _wait(lambda: recorder.counts().get('/disc/measurement') == 50)
    finally:
        assert spin.stop()
        recorder.close()
        source.destroy_node()
        recorder.destroy_node()
    with integrity.open_bag(out) as bag:
        assert bag.topics() == {'/disc/measurement': 'inv_interfaces/msg/Measurement'}


# --- as a process -------------------------------------------------------------------------

N_SUB = 3000
SUB_TOPIC = '/rec_proc/measurement'


def _start_recorder(out):
    cmd = [sys.executable, '-m', 'inv_bag.recorder_node', '--ros-args',
           '-p', f'output:={out}', '-p', f'topics:=["{SUB_TOPIC}:inv_interfaces/msg/Measurement"]',
           '-p', 'flush_period:=0.2']
    env = dict(os.environ, PYTHONUNBUFFERED='1')
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env)


def _publish_burst(ctx, proc):
    """Wait for the recorder process, publish N_SUB measurements in paced bursts."""
    node = rclpy.create_node('burst_client', context=ctx)
    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=N_SUB,
                     reliability=ReliabilityPolicy.RELIABLE)
    pub = node.create_publisher(Measurement, SUB_TOPIC, qos)
    try:
        ok = _wait(lambda: pub.get_subscription_count() >= 1 or proc.poll() is not None)
        assert ok and proc.poll() is None, f'recorder did not come up: {proc.poll()}'
        time.sleep(0.3)
        for k in range(N_SUB):
            pub.publish(Measurement(step=k, p=float(k)))
            if k % 250 == 249:
                time.sleep(0.08)   # bursts of 250 at ~3k msg/s: what the recorder sustains
    finally:
        return node   # destroyed by the caller after the signal (keeps the writer alive)


def _finish(proc, timeout=WAIT_S):
    try:
        stdout, stderr = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        stdout, stderr = proc.communicate(timeout=5)
        pytest.fail(f'recorder did not exit: {stderr[-2000:]}')
    lines = [ln for ln in stdout.splitlines() if ln.startswith('RECORDED ')]
    return (json.loads(lines[-1][len('RECORDED '):]) if lines else None), stderr


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM], ids=['SIGINT', 'SIGTERM'])
def test_process_stopped_by_signal_keeps_every_message(ros_context, tmp_path, sig):
    out = tmp_path / f'{sig.name}.mcap'
    proc = _start_recorder(out)
    node = None
    try:
        node = _publish_burst(ros_context, proc)
        proc.send_signal(sig)            # at once: the recorder drains what was delivered
        report, stderr = _finish(proc)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
        if node is not None:
            node.destroy_node()
    assert proc.returncode == 0, stderr[-2000:]
    assert report is not None and report['signal'] == sig.name, stderr[-2000:]
    assert report['files'] == [str(out)] and report['bytes'] == out.stat().st_size
    check = integrity.check_bag(out)
    assert check.complete, check.reason
    steps = _steps(out, SUB_TOPIC, Measurement)
    assert len(steps) == report['counts'][SUB_TOPIC] == check.message_count
    assert steps == list(range(len(steps))), 'recorded messages are not a gapless prefix'
    assert len(steps) == N_SUB, f'recorded {len(steps)} of {N_SUB} published'



def test_process_killed_leaves_a_truncated_recoverable_file(ros_context, tmp_path):
    out = tmp_path / 'killed.mcap'
    proc = _start_recorder(out)
    node = None
    try:
        node = _publish_burst(ros_context, proc)
        # observable, bounded: every message is in a finished chunk on disk (flush_period
        # 0.2 s closes the open chunk), i.e. a recovery of the file as it is now has them all
        probe = tmp_path / 'probe.mcap'

        def all_on_disk() -> bool:
            try:
                return integrity.recover(out, probe).counts.get(SUB_TOPIC, 0) == N_SUB
            except (OSError, ValueError):
                return False
        assert _wait(all_on_disk, period=0.05), 'the recorder never wrote every message'
        proc.kill()
        proc.wait(WAIT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
        if node is not None:
            node.destroy_node()
    check = integrity.check_bag(out)
    assert not check.complete and 'truncated' in check.reason
    with pytest.raises(integrity.TruncatedBagError, match='--recover'):
        integrity.open_bag(out)
    report = integrity.recover(out, tmp_path / 'recovered.mcap')
    assert report.counts == {SUB_TOPIC: N_SUB}, str(report)
    steps = _steps(tmp_path / 'recovered.mcap', SUB_TOPIC, Measurement)
    assert steps == list(range(N_SUB))
