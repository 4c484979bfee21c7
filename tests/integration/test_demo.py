"""./run demo end to end on a short scenario; the bag read by independent readers."""

from __future__ import annotations

import re
import subprocess
import sys
import textwrap

import pytest

SCENARIO = textwrap.dedent('''
    name: short
    steps: 900
    gain: [[0.08, 0.06], [-0.02, 0.16]]
    grid: {kind: bang_bang, period: 7}
    requests:
      - {at_step: 100, p: 500.0, q: 0.0}
      - {at_step: 300, p: 900.0, q: 100.0}
      - {at_step: 300, p: suggestion, q: suggestion}
      - {at_step: 500, p: .nan, q: 0.0}
      - {at_step: 600, p: 3000.0, q: -611.0}
''')

from inv_bringup.names import recorded_topics  # noqa: E402

TYPES = recorded_topics('/inverter')
DECISIONS = next(t for t in TYPES if t.endswith('/decisions'))


@pytest.fixture(scope='module')
def demo_pair(tmp_path_factory):
    """Two ./run demo processes at once on this host (issue 9: each on its own domain)."""
    d = tmp_path_factory.mktemp('demo')
    (d / 'short.yaml').write_text(SCENARIO)
    procs = []
    for name in ('short', 'other'):
        bag = d / f'{name}.mcap'
        procs.append((subprocess.Popen([sys.executable, '-m', 'inv_bringup.demo',
                                        str(d / 'short.yaml'), '--bag', str(bag)],
                                       stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                       text=True), bag))
    out = []
    for p, bag in procs:
        try:
            so, se = p.communicate(timeout=400)
        except subprocess.TimeoutExpired:
            p.kill()
            so, se = p.communicate()
        out.append((subprocess.CompletedProcess(p.args, p.returncode, so, se), bag))
    return out


@pytest.fixture(scope='module')
def demo_run(demo_pair):
    return demo_pair[0]


def test_two_demos_at_once_both_pass(demo_pair):
    domains = []
    for r, bag in demo_pair:
        assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
        assert 'verification: PASSED' in r.stdout
        m = re.search(r'ROS domain (\d+) \(reserved for this demo\)', r.stdout)
        assert m, r.stdout[:2000]
        domains.append(int(m.group(1)))
        # one simulator run in each bag: nothing from the other suite
        from inv_bag.bagdata import load_run
        run = load_run(bag)
        assert len(set(run.truth['run_id'].tolist())) == 1
        assert 'EXTRA' not in r.stdout and 'LOST' not in r.stdout
    assert domains[0] != domains[1]


def test_demo_passes_its_verification(demo_run):
    r, bag = demo_run
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    out = r.stdout
    assert 'verification: PASSED' in out
    assert re.search(r'steps under admitted setpoints: \d+, violations: 0 OK', out)
    assert 'REFUSED' in out and 'finite' in out
    assert out.count('crossed: OK') >= 2            # [900, 100] and [3000, -611] from the origin
    for png in ('short_region.png', 'short_timeseries.png'):
        f = bag.parent / png
        assert f.exists() and f.stat().st_size > 10_000


def _published(out: str) -> dict:
    return {m.group(1): (int(m.group(2)), int(m.group(3)))
            for m in re.finditer(r'^(/\S+)\s+(\d+)\s+(\d+)', out, re.M)}


def test_bag_read_by_rosbags(demo_run):
    from rosbags.highlevel import AnyReader
    r, bag = demo_run
    counts = _published(r.stdout)
    assert set(counts) == set(TYPES)
    assert all(pub == rec for pub, rec in counts.values()), counts
    with AnyReader([bag]) as reader:
        topics = {c.topic: c.msgtype for c in reader.connections}
        assert topics == TYPES
        n = {}
        steps = []
        for conn, _t, raw in reader.messages():
            n[conn.topic] = n.get(conn.topic, 0) + 1
            if conn.topic == '/inverter/truth':
                msg = reader.deserialize(raw, conn.msgtype)
                steps.append(msg.step)
                assert not (msg.violation and msg.certificate_id)
        assert {t: c for t, c in n.items()} == {t: c[1] for t, c in counts.items()}
        assert steps == list(range(len(steps)))      # one truth per step, in order, no gap


def test_bag_schemas_and_channels(demo_run):
    from mcap.reader import make_reader
    _r, bag = demo_run
    with open(bag, 'rb') as f:
        reader = make_reader(f)
        header = reader.get_header()
        summary = reader.get_summary()
    assert header.profile == 'ros2'
    assert summary is not None and summary.statistics.message_count > 0
    names = {s.name: s for s in summary.schemas.values()}
    assert set(names) == set(TYPES.values())
    for s in names.values():
        assert s.encoding == 'ros2msg'
        assert b'MSG: std_msgs/Header' in s.data or s.name.endswith('PlantParams')
    for ch in summary.channels.values():
        assert ch.message_encoding == 'cdr'
        assert 'offered_qos_profiles' in ch.metadata and 'topic_type_hash' in ch.metadata
        assert summary.schemas[ch.schema_id].name == TYPES[ch.topic]


JS_PACKAGES = ['@mcap/core@2.2.2', 'fzstd@0.1.1', '@foxglove/rosmsg@5.0.5',
               '@foxglove/rosmsg2-serialization@3.1.0']


def _js_stack():
    """node_modules with the pinned JS readers (cached in .setup/js), or a skip reason."""
    import shutil
    from pathlib import Path
    if not shutil.which('node') or not shutil.which('npm'):
        return None, 'node/npm not installed'
    root = Path(__file__).resolve().parents[2] / '.setup' / 'js'
    stamp = root / ('installed-' + '-'.join(p.replace('/', '_') for p in JS_PACKAGES))
    if not stamp.exists():
        root.mkdir(parents=True, exist_ok=True)
        r = subprocess.run(['npm', 'install', '--no-audit', '--no-fund', '--silent',
                            '--prefix', str(root), *JS_PACKAGES],
                           capture_output=True, text=True, timeout=240)
        if r.returncode != 0:
            return None, f'npm install failed: {r.stderr.strip()[-300:]}'
        stamp.touch()
    return root / 'node_modules', None


def test_bag_decoded_by_the_javascript_stack(demo_run):
    """@mcap/core + @foxglove/rosmsg2-serialization (what Foxglove uses) decode every message."""
    import json
    import os
    from pathlib import Path
    r, bag = demo_run
    modules, why = _js_stack()
    if modules is None:
        pytest.skip(why)
    script = Path(__file__).resolve().parents[2] / 'tools' / 'decode_bag_js.mjs'
    out = subprocess.run(['node', str(script), str(bag)], capture_output=True, text=True,
                         timeout=120, env={**os.environ, 'NODE_PATH': str(modules)})
    assert out.returncode == 0, out.stderr[-2000:]
    got = json.loads(out.stdout)
    assert got['profile'] == 'ros2'
    assert got['counts'] == {t: rec for t, (_pub, rec) in _published(r.stdout).items()}
    assert got['statistics_message_count'] == sum(got['counts'].values())
    assert {name for name, enc, _n in got['schemas'] if enc == 'ros2msg'} == set(TYPES.values())
    assert all(enc == 'cdr' and has_hash for _t, enc, has_hash in got['channels'])
    m = got['first']['/inverter/measurement']
    assert m['header']['frame_id'] == 'inverter' and m['step'] == '0' and m['ts'] == 0.001
    d = got['first'][DECISIONS]
    assert (d['p_ref_requested'], d['q_ref_requested']) == (500.0, 0.0)
    assert d['admitted'] is True and d['certificate']['mode'] == 'sampled'
    assert d['certificate']['gain'] == [0.08, 0.06, -0.02, 0.16]
    assert d['certificate']['params']['u_max'] == 115.5
    assert 'json' not in d['certificate'] and d['certificate']['steady_u_max'] > 0


def test_verification_of_a_doctored_bag_says_failed(demo_run, tmp_path):
    """The demo's checks on the recorded bag: the genuine one PASSES, a copy with one
    violation recorded under an admitted setpoint FAILS with exit 1."""
    from rclpy.serialization import deserialize_message, serialize_message

    from inv_bag import integrity, mcap_bag as mb
    from inv_interfaces.msg import VoltageTruth
    _r, bag = demo_run
    done = {'step': None}

    def doctor(topic, data):
        if not topic.endswith('/truth') or done['step'] is not None:
            return data
        m = deserialize_message(data, VoltageTruth)
        if not m.certificate_id:
            return data
        m.u_mag = m.u_max + 0.01
        done['step'] = m.step
        return serialize_message(m)

    def copy(dst, alter=None):
        with integrity.open_bag(bag) as b, mb.BagWriter(dst) as w:
            ids = {t: w.add_topic(t, ty) for t, ty in b.topics().items()}
            for topic, _ty, log_ns, pub_ns, data in b.messages():
                w.write(ids[topic], alter(topic, data) if alter else data, log_ns, pub_ns)
        return dst

    def verify(path):
        return subprocess.run([sys.executable, '-m', 'inv_bringup.verify', str(path)],
                              capture_output=True, text=True, timeout=120)
    good = verify(copy(tmp_path / 'same.mcap'))
    assert good.returncode == 0 and 'verification: PASSED' in good.stdout, good.stdout
    assert good.stdout.count('crossed: OK') >= 2
    r = verify(copy(tmp_path / 'doctored.mcap', doctor))
    assert done['step'] is not None
    assert r.returncode == 1, r.stdout + r.stderr
    assert 'verification: FAILED' in r.stdout
    assert f'violations: 1 FAIL (first at step {done["step"]})' in r.stdout
    bad = verify(tmp_path / 'missing.mcap')
    assert bad.returncode == 2 and 'missing.mcap' in bad.stderr


def test_the_robust_scenario_refuses_what_only_the_exact_model_admits_and_holds_the_rest(
        tmp_path):
    """scenarios/robust.yaml (issue 22): L known to +-10 %, the simulated plant at the box's
    corner L = 3.6 mH. The request the exact model admits is rejected with a witness on that
    plant (replayed by the simulator), the robust admission is applied and held with 0
    violations on it, and the bag re-certifies and audits under the recorded model."""
    from pathlib import Path
    from inv_bag.bagdata import load_run
    scn = Path(__file__).parents[2] / 'ros_ws/src/inv_bringup/scenarios/robust.yaml'
    bag = tmp_path / 'robust.mcap'
    r = subprocess.run([sys.executable, '-m', 'inv_bringup.demo', str(scn), '--bag', str(bag)],
                       capture_output=True, text=True, timeout=400)
    out = r.stdout
    assert r.returncode == 0 and 'verification: PASSED' in out, out[-3000:] + r.stderr[-3000:]
    rows = [ln for ln in out.splitlines() if re.match(r'\s*[12]\s+\d+ \[', ln)]
    assert 'REJECTED' in rows[0] and 'L = 3.6 mH of the box' in rows[0], rows
    assert 'ADMITTED (scheduled)' in rows[1] and 'for every plant with' in rows[1], rows
    assert re.search(r'witness of \[1900\.0, -250\.0\]: step 3, .* upper limit crossed: OK', out)
    assert re.search(r'steps under admitted setpoints: [1-9]\d*, violations: 0 OK', out), out
    assert 'applied by the controller at step' in out
    run = load_run(bag)
    certs = [d['certificate'] for d in run.decisions]
    assert all(c.uncertainty == ((0.12, 0.12), (0.0036, 0.0044), None) for c in certs), certs
    a = subprocess.run([sys.executable, '-m', 'inv_bag.replay', str(bag), '--audit'],
                       capture_output=True, text=True, timeout=300)
    assert a.returncode == 0 and 'recertify: PASSED' in a.stdout and 'audit: PASSED' in a.stdout, \
        a.stdout[-3000:] + a.stderr[-2000:]
