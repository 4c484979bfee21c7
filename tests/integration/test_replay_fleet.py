"""./run replay on a fleet bag: each inverter's suite checked on its own (its run ids and
steps coincide with the others'), --namespace NS for one, an altered suite named, and the
fleet audit as fast per recorded step as one suite's (it walked back over the other
inverters' commands: 12 minutes for a one-minute ./run up --fleet recording; the cost per
step is measured by ./run bench audit)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip('rclpy')
from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402

from inv_bag import integrity, mcap_bag as mb  # noqa: E402
from inv_bag.bagdata import load_run, load_runs, suite_namespaces  # noqa: E402
from inv_bag.replay import main as replay_main  # noqa: E402
from inv_interfaces.msg import Command  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
SCN = ROOT / 'ros_ws/src/inv_bringup/scenarios/fleet.yaml'
SUITES = ['/inv1', '/inv2', '/inv3']


@pytest.fixture(scope='module')
def fleet_bag(tmp_path_factory):
    bag = tmp_path_factory.mktemp('fleet') / 'fleet.mcap'
    r = subprocess.run([sys.executable, '-m', 'inv_bringup.demo', str(SCN), '--bag', str(bag)],
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    return bag


def _copy(src, dst, *, only=None, rename=None, alter=None):
    """Copy a bag message by message: only the topics ``only(topic)`` accepts, renamed by
    ``rename(topic)``, data changed by ``alter(topic, data)``."""
    with integrity.open_bag(src) as b, mb.BagWriter(dst) as w:
        ids = {}
        for t, ty in b.topics().items():
            if only is None or only(t):
                ids[t] = w.add_topic(rename(t) if rename else t, ty)
        for topic, _ty, log_ns, pub_ns, data in b.messages(list(ids)):
            w.write(ids[topic], alter(topic, data) if alter else data, log_ns, pub_ns)
    return dst


def _replay(capsys, *argv):
    rc = replay_main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out + out.err


def test_each_suite_of_a_fleet_bag_is_audited_on_its_own(fleet_bag, capsys):
    with integrity.open_bag(fleet_bag) as b:
        assert suite_namespaces(b.counts()) == SUITES
    rc, out = _replay(capsys, fleet_bag, '--audit')
    assert rc == 0, out[-4000:]
    assert 'a fleet bag of 3 suites (/inv1, /inv2, /inv3)' in out, out[:2000]
    for i, ns in enumerate(SUITES, 1):
        assert f'== suite {ns} ({i} of 3) ==' in out, out[-4000:]
    assert out.count('audit: PASSED') == 3 and 'audit of 3 suites: every suite PASSED' in out
    # inv2 holds [200, 0] before any certificate (fleet3.yaml): from its commands, said so
    assert 'hold setpoint [200, 0]' in out


def test_one_pass_gives_what_one_suite_at_a_time_gives(fleet_bag):
    runs = load_runs(fleet_bag, SUITES)
    for ns in SUITES:
        one = load_run(fleet_bag, ns)
        assert runs[ns].counts == one.counts, ns
        assert len(runs[ns].diagnostics) == len(one.diagnostics) > 0, ns
        for col in ('meas', 'cmd', 'truth'):
            for k, v in one.__dict__[col].items():
                assert list(runs[ns].__dict__[col][k]) == list(v), (ns, col, k)
        assert [d['cert_id'] for d in runs[ns].decisions] == \
            [d['cert_id'] for d in one.decisions], ns


def test_namespace_selects_one_suite(fleet_bag, capsys):
    rc, out = _replay(capsys, fleet_bag, '--audit', '--namespace', 'inv2')
    assert rc == 0, out[-3000:]
    assert '== suite /inv2 (1 of 1) ==' in out and '/inv1 (' not in out, out[-3000:]
    rc, out = _replay(capsys, fleet_bag, '--audit', '--namespace', '/inv9')
    assert rc == 2 and 'no suite in namespace /inv9' in out and '/inv1, /inv2, /inv3' in out, out


def test_an_altered_suite_is_the_one_named(fleet_bag, tmp_path, capsys):
    def alter(topic, data):
        if topic != '/inv3/command':
            return data
        m = deserialize_message(data, Command)
        if m.step == 200:
            m.u_p *= 1.001
        return serialize_message(m)
    bad = _copy(fleet_bag, tmp_path / 'bad.mcap', alter=alter)
    rc, out = _replay(capsys, bad, '--audit')
    assert rc == 1, out[-3000:]
    assert 'audit of 3 suites: FAILED: /inv3' in out, out[-3000:]
    inv3 = out.split('== suite /inv3')[1]
    assert re.search(r'run \d+ step 200: command u = ', inv3), inv3[:3000]


def test_a_suite_audits_in_the_fleet_bag_as_it_does_alone(fleet_bag, tmp_path, capsys):
    """The audit of one suite of the fleet bag is the audit of that suite copied alone into a
    single-suite bag: same steps, same checks, same verdicts (the speed per step is measured by
    ``./run bench audit``, not here)."""
    single = _copy(fleet_bag, tmp_path / 'single.mcap',
                   only=lambda t: t.startswith('/inv1/'),
                   rename=lambda t: t.replace('/inv1/', '/inverter/'))
    assert len(load_run(single).truth['step']) == \
        len(load_runs(fleet_bag, SUITES)['/inv1'].truth['step']) > 0
    rc_f, out_f = _replay(capsys, fleet_bag, '--audit', '--namespace', 'inv1')
    rc_s, out_s = _replay(capsys, single, '--audit')
    assert rc_f == rc_s == 0, (out_f[-2000:], out_s[-2000:])

    def checks(out):
        return sorted(re.sub(r'/inv1/|/inverter/', '/NS/', line).strip()
                      for line in out.splitlines()
                      if re.match(r'\s*(ok|FAIL)\b', line.strip()) or ' checked' in line)
    assert checks(out_f) == checks(out_s), (out_f[-2000:], out_s[-2000:])


def test_namespace_republishes_only_that_suites_topics(fleet_bag):
    from inv_bag.replay import _namespace_topics
    got = _namespace_topics(fleet_bag, 'inv2')
    assert got and all(t.startswith('/inv2/') for t in got), got
    assert set(got) == {'/inv2/measurement', '/inv2/command', '/inv2/truth', '/inv2/setpoint',
                        '/inv2/setpoint_ack', '/inv2/decisions'}, got
    assert _namespace_topics(fleet_bag, '/inv2', ['/inv2/truth', '/inv1/truth']) == \
        ['/inv2/truth']
    with pytest.raises(ValueError, match='no suite in namespace /inv7'):
        _namespace_topics(fleet_bag, '/inv7')
