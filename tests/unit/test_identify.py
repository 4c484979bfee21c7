"""Identification of R and L (inv_identify) on simulator runs whose true plant is not nominal.

The runs (tests/identify_runs.py): the ROS-free simulator with its true plant and bounded
uniform sensor noise, the control law computed with the nominal plant, a new setpoint every
300 steps (the excitation docs/identify.md asks for).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

from inv_core import PlantParams
from inv_core.defaults import DEFAULT_TS
from inv_identify import paramfile
from inv_identify.alarm import ERROR, OK, PlantAlarm, StateTube
from inv_identify.estimate import IdentificationError, identify, identify_recording
from inv_identify.samples import regression_samples

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from identify_runs import NOMINAL, simulate  # noqa: E402


def _width(interval):
    return math.log(interval[1] / interval[0])


#: (R factor, L factor, delay of the simulated loop)
PLANTS = [(0.7, 0.9, 0), (1.3, 1.1, 0), (1.0, 0.95, 1), (0.7, 0.9, 1), (1.2, 0.8, 0)]


@pytest.mark.parametrize('fr, fl, delay', PLANTS)
def test_interval_contains_the_truth_and_shrinks_with_more_data(fr, fl, delay):
    true = PlantParams(r=NOMINAL.r * fr, l=NOMINAL.l * fl)
    meas, cmd, _ = simulate(true, 8000, delay=delay, seed=int(fr * 10 + fl * 100))
    widths = []
    for n in (1000, 8000):
        sub_m = {k: v[:n] for k, v in meas.items()}
        sub_c = {k: v[:n] for k, v in cmd.items()}
        # at 99.9 %: a deterministic table of ten boxes (the 95 % statement is the coverage
        # test's); a miss here is a bias, not the 5 % the confidence allows
        best, tried = identify_recording(sub_m, sub_c, DEFAULT_TS, NOMINAL.omega,
                                         confidence=0.999)
        assert best.delay == delay, (
            f'{n} steps: chose delay {best.delay}, the simulator ran {delay}: residuals '
            f'{ {d: getattr(r, "residual_rms", r) for d, r in tried.items()} }')
        assert best.contains(true.r, true.l), (
            f'{n} steps: true R {true.r:.5g} ohm, L {true.l:.5g} H outside the identified box '
            f'R {best.r_interval}, L {best.l_interval}')
        assert not best.contains(NOMINAL.r, NOMINAL.l) or (fr, fl) == (1.0, 1.0), (
            f'{n} steps: the nominal plant is inside the box of a perturbed plant: '
            f'R {best.r_interval}, L {best.l_interval}')
        widths.append((_width(best.r_interval), _width(best.l_interval)))
    assert widths[1][0] < 0.6 * widths[0][0] and widths[1][1] < 0.6 * widths[0][1], (
        f'the intervals did not shrink with 8x the data: (ln R, ln L) widths {widths}')


def test_coverage_of_the_box_over_seeds():
    """The box is stated at 95 %: over 20 independent runs it must miss rarely (>= 16)."""
    true = PlantParams(r=NOMINAL.r * 0.8, l=NOMINAL.l * 0.92)
    hits = []
    for seed in range(20):
        meas, cmd, _ = simulate(true, 1500, seed=100 + seed)
        best, _ = identify_recording(meas, cmd, DEFAULT_TS, NOMINAL.omega, delay=0)
        hits.append(best.contains(true.r, true.l))
    assert sum(hits) >= 16, f'the 95 % box held the true plant in {sum(hits)} of 20 runs'


def test_residual_is_the_sensor_noise_when_the_model_is_right():
    true = PlantParams(r=NOMINAL.r * 0.7, l=NOMINAL.l * 0.9)
    meas, cmd, _ = simulate(true, 3000, noise=(3.0, 3.0, 0.0))
    best, tried = identify_recording(meas, cmd, DEFAULT_TS, NOMINAL.omega)
    # uniform on [-3, 3]: sd sqrt(3); e = n_{k+1} - phi n_k (|phi| ~ 0.97): sd ~ sqrt(2) sqrt(3)
    expect = math.sqrt(3.0) * math.sqrt(1.0 + 0.97 ** 2)
    for got in best.residual_rms:
        assert abs(got / expect - 1.0) < 0.15, f'residual {best.residual_rms} vs {expect:.3g}'
    wrong = tried[1]
    assert math.hypot(*wrong.residual_rms) > 3 * math.hypot(*best.residual_rms), (
        f'a wrong delay should leave the command in the residual: {wrong.residual_rms}')


def test_a_grid_off_its_nominal_frequency_is_fitted():
    """0.2 Hz off 50 Hz: held at the nominal omega the fit misses L (the structure check
    says so); fitted, the box holds R, L and omega."""
    true = PlantParams(r=NOMINAL.r * 0.7, l=NOMINAL.l * 0.9, omega=NOMINAL.omega + 1.26)
    meas, cmd, _ = simulate(true, 4000)
    fitted, _ = identify_recording(meas, cmd, DEFAULT_TS, NOMINAL.omega, delay=0)
    assert fitted.contains(true.r, true.l), (fitted.r_interval, fitted.l_interval)
    lo, hi = fitted.omega_interval
    assert lo <= true.omega <= hi, f'omega {true.omega} outside [{lo}, {hi}]'
    held, _ = identify_recording(meas, cmd, DEFAULT_TS, NOMINAL.omega, delay=0, fit_omega=False)
    assert held.omega_interval is None and held.omega == NOMINAL.omega
    assert not held.contains(true.r, true.l) and held.chi2_p < 1e-3, (
        f'held at the nominal omega the box should miss L and fail the structure check: '
        f'L {held.l_interval}, chi2 {held.chi2:.3g}, p {held.chi2_p:.3g}')


def test_noise_free_data_recovers_the_plant_to_float_accuracy():
    true = PlantParams(r=NOMINAL.r * 1.25, l=NOMINAL.l * 0.93)
    meas, cmd, _ = simulate(true, 1500, noise=(0.0, 0.0, 0.0))
    best, _ = identify_recording(meas, cmd, DEFAULT_TS, NOMINAL.omega)
    assert best.contains(true.r, true.l), (best.r_interval, best.l_interval, true)
    assert best.r == pytest.approx(true.r, rel=1e-8) and best.l == pytest.approx(true.l, rel=1e-8)


def test_a_run_holding_one_setpoint_is_refused_as_not_exciting():
    meas, cmd, _ = simulate(NOMINAL, 2000, hold=(0.0, 0.0))
    with pytest.raises(IdentificationError, match='excite'):
        identify(regression_samples(meas, cmd, 0), DEFAULT_TS, NOMINAL.omega)


@pytest.mark.parametrize('bad, match', [
    (dict(confidence=1.0), 'confidence'), (dict(confidence=float('nan')), 'confidence'),
    (dict(ts=0.0), 'ts'), (dict(omega=-1.0), 'omega')])
def test_bad_arguments_are_refused(bad, match):
    meas, cmd, _ = simulate(NOMINAL, 200)
    kw = dict(ts=DEFAULT_TS, omega=NOMINAL.omega, confidence=0.95) | bad
    with pytest.raises(IdentificationError, match=match):
        identify(regression_samples(meas, cmd, 0), kw['ts'], kw['omega'],
                 confidence=kw['confidence'])


def test_too_few_samples_and_bad_columns():
    meas, cmd, _ = simulate(NOMINAL, 10)
    with pytest.raises(IdentificationError, match='samples'):
        identify(regression_samples(meas, cmd, 0), DEFAULT_TS, NOMINAL.omega)
    with pytest.raises(ValueError, match='delay'):
        regression_samples(meas, cmd, 2)
    with pytest.raises(ValueError, match='columns'):
        regression_samples({'step': [1]}, cmd, 0)


def test_repeated_and_missing_steps_are_aligned():
    """A republished measurement counts once; a missing command drops its samples only."""
    meas, cmd, _ = simulate(NOMINAL, 400)
    dup = {k: np.concatenate([v, v[100:110]]) for k, v in meas.items()}
    keep = np.ones(cmd['step'].shape[0], bool)
    keep[200] = False
    gap = {k: v[keep] for k, v in cmd.items()}
    s = regression_samples(dup, gap, 0)
    # 400 steps: k = 1..398 have k - 1 and k + 1; step 200's command missing removes k = 200
    # (its command) and k = 201 (its instrument)
    assert len(s) == 398 - 2, len(s)
    assert 200 not in s.step and 201 not in s.step


def test_parameter_file_round_trip(tmp_path):
    true = PlantParams(r=NOMINAL.r * 0.7, l=NOMINAL.l * 0.9)
    meas, cmd, _ = simulate(true, 2000, delay=1)
    best, _ = identify_recording(meas, cmd, DEFAULT_TS, NOMINAL.omega)
    path = paramfile.write(best, tmp_path / 'plant.yaml', source='test')
    for node in paramfile.NODES:
        unc, delay = paramfile.read(path, node)
        assert unc.r == pytest.approx(best.r_interval, rel=1e-12), (node, unc.r)
        assert unc.l == pytest.approx(best.l_interval, rel=1e-12), (node, unc.l)
        assert unc.contains(true.r, true.l, NOMINAL.omega, NOMINAL)
        assert delay == 1
    (tmp_path / 'bad.yaml').write_text(
        '/**/admission:\n  ros__parameters:\n    plant.uncertainty.r_lo: 1\n')
    with pytest.raises(paramfile.ParamFileError, match='r_hi'):
        paramfile.read(tmp_path / 'bad.yaml')


def test_parameter_file_is_read_by_rclpy(ros_context, tmp_path):
    """The file's node sections reach a node of that name in a namespace (rcl's parser)."""
    from rclpy.node import Node
    true = PlantParams(r=NOMINAL.r * 0.7, l=NOMINAL.l * 0.9)
    meas, cmd, _ = simulate(true, 2000)
    best, _ = identify_recording(meas, cmd, DEFAULT_TS, NOMINAL.omega)
    path = paramfile.write(best, tmp_path / 'plant.yaml')
    node = Node('admission', namespace='/inverter', context=ros_context,
                cli_args=['--ros-args', '--params-file', str(path)])
    try:
        got = {n: p.value for n, p in node._parameter_overrides.items()}
    finally:
        node.destroy_node()
    want = paramfile.uncertainty_params(best)
    assert got == want, f'rclpy read {got}, the file says {want}'


# --- the alarm ------------------------------------------------------------------------------

def _feed(alarm, meas, cmd):
    for i in range(meas['step'].shape[0]):
        alarm.observe(step=int(meas['step'][i]), run_id=int(meas['run_id'][i]),
                      p=float(meas['p'][i]), q=float(meas['q'][i]), vg=float(meas['vg'][i]),
                      u_p=float(cmd['u_p'][i]), u_q=float(cmd['u_q'][i]))


@pytest.mark.parametrize('fr, fl, delay, level', [(0.8, 0.95, 0, OK), (1.0, 0.8, 0, ERROR),
                                                   (1.6, 1.0, 0, ERROR), (1.2, 1.05, 1, OK),
                                                   (1.0, 1.15, 1, ERROR)])
def test_alarm_on_the_identified_box(fr, fl, delay, level):
    from inv_certificate.uncertainty import PlantUncertainty
    declared = PlantUncertainty.relative(NOMINAL, r=0.3, l=0.1)
    true = PlantParams(r=NOMINAL.r * fr, l=NOMINAL.l * fl)
    meas, cmd, _ = simulate(true, 3000, delay=delay)
    alarm = PlantAlarm(NOMINAL, DEFAULT_TS, declared, delay=delay, window=2000, every=500)
    _feed(alarm, meas, cmd)
    st = alarm.status()
    assert st.identification is not None, st.message
    assert st.level == level and st.refuse == (level == ERROR), (
        f'true plant R x{fr}, L x{fl}: level {st.level}, message {st.message}')


def test_alarm_without_excitation_says_so_and_does_not_refuse():
    meas, cmd, _ = simulate(NOMINAL, 1000, hold=(0.0, 0.0))
    alarm = PlantAlarm(NOMINAL, DEFAULT_TS, None, window=800, every=200)
    _feed(alarm, meas, cmd)
    st = alarm.status()
    assert st.level == OK and not st.refuse and 'nothing identified' in st.message, st.message


def test_a_plant_found_outside_stays_refused_through_a_quiet_window():
    # resting at a setpoint after the alarm shows nothing new: the plant found outside the
    # box is not taken back in (seen in the admission node: the refusals stopped the
    # excitation, the next window was quiet and the alarm went back to OK)
    from inv_certificate.uncertainty import PlantUncertainty
    declared = PlantUncertainty.relative(NOMINAL, r=0.3, l=0.1)
    true = PlantParams(r=NOMINAL.r, l=NOMINAL.l * 0.75)
    meas, cmd, _ = simulate(true, 3000)
    alarm = PlantAlarm(NOMINAL, DEFAULT_TS, declared, window=2000, every=500)
    _feed(alarm, meas, cmd)
    assert alarm.status().refuse, alarm.status().message
    quiet, qcmd, _ = simulate(true, 2600, hold=(0.0, 0.0))
    quiet['step'] = quiet['step'] + 5000
    qcmd['step'] = qcmd['step'] + 5000
    _feed(alarm, quiet, qcmd)
    st = alarm.status()
    assert st.level == ERROR and st.refuse, st.message
    assert 'nothing identified' in st.message, st.message


def test_alarm_on_the_trajectory():
    true = PlantParams(r=NOMINAL.r * 0.9, l=NOMINAL.l * 0.95)
    meas, cmd, states = simulate(true, 600, noise=(2.0, 2.0, 0.0), hold=(800.0, 100.0))
    inside = PlantAlarm(NOMINAL, DEFAULT_TS, None, window=400, every=10_000, noise=(2.0, 2.0))
    inside.set_tube(StateTube.from_states(0, states, 1.0))
    _feed(inside, meas, cmd)
    assert inside.status().level == OK and not inside.status().refuse, inside.status().message
    shifted = states.copy()
    shifted[300:] += [20.0, 0.0]                       # the plant leaves the set at step 300
    outside = PlantAlarm(NOMINAL, DEFAULT_TS, None, window=400, every=10_000, noise=(2.0, 2.0))
    outside.set_tube(StateTube.from_states(0, shifted, 1.0))
    _feed(outside, meas, cmd)
    st = outside.status()
    assert st.level == ERROR and st.refuse and 'step 300' in st.message, st.message


# --- ./run identify on a bag ----------------------------------------------------------------

def _write_bag(path, meas, cmd, namespace='/inverter'):
    """A bag as the recorder writes it (the suite's BagWriter, rclpy's serialiser)."""
    from rclpy.serialization import serialize_message
    from inv_bag.mcap_bag import BagWriter
    from inv_interfaces.msg import Command, Measurement
    with BagWriter(path) as w:
        cm = w.add_topic(f'{namespace}/measurement', 'inv_interfaces/msg/Measurement')
        cc = w.add_topic(f'{namespace}/command', 'inv_interfaces/msg/Command')
        for i in range(meas['step'].shape[0]):
            t = 1_000_000_000 + i * 1_000_000
            m = Measurement(step=int(meas['step'][i]), run_id=int(meas['run_id'][i]),
                            ts=DEFAULT_TS, p=float(meas['p'][i]), q=float(meas['q'][i]),
                            vg=float(meas['vg'][i]))
            w.write(cm, serialize_message(m), t, t)
            c = Command(step=int(cmd['step'][i]), run_id=int(cmd['run_id'][i]),
                        u_p=float(cmd['u_p'][i]), u_q=float(cmd['u_q'][i]))
            w.write(cc, serialize_message(c), t + 1000, t + 1000)
    return path


def test_run_identify_on_a_bag(tmp_path, capsys):
    from inv_identify.cli import main
    true = PlantParams(r=NOMINAL.r * 0.7, l=NOMINAL.l * 0.9)
    meas, cmd, _ = simulate(true, 3000, delay=1)
    bag = _write_bag(tmp_path / 'run.mcap', meas, cmd)
    out = tmp_path / 'identified.yaml'
    rc = main([str(bag), '--confidence', '0.99', '--out', str(out)])
    text = capsys.readouterr().out
    assert rc == 0, text
    assert '99 % interval' in text and 'residual' in text and 'delay 1' in text, text
    assert 'chosen' in text.split('delay 1:')[1].splitlines()[0], text
    unc, delay = paramfile.read(out, 'controller')
    assert unc.contains(true.r, true.l, NOMINAL.omega, NOMINAL) and delay == 1, (unc, delay)
    assert not unc.contains(NOMINAL.r, NOMINAL.l, NOMINAL.omega, NOMINAL), unc


def test_run_identify_refuses_a_bag_without_excitation(tmp_path, capsys):
    from inv_identify.cli import main
    meas, cmd, _ = simulate(NOMINAL, 500, hold=(0.0, 0.0))
    bag = _write_bag(tmp_path / 'rest.mcap', meas, cmd)
    rc = main([str(bag)])
    err = capsys.readouterr().err
    assert rc == 1 and 'excite' in err, (rc, err)
    assert main([str(tmp_path / 'missing.mcap')]) == 2
