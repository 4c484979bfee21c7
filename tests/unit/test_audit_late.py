"""The audit checks what really happened in real time: late commands (an older command
held by the simulator's zero-order hold) are counted apart as outside the proof, their true
U is still checked, and a real violation fails with an explanation.

The runs are generated here by the simulator core (``inv_sim.simulator``, exact ZOH) and the
control law (``inv_core.control_input``), with a seeded pattern of late arrivals modelled as
the real-time simulator node behaves: at tick k it applies the newest command that has
arrived by then. Nothing is taken from the audit's own code path.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from inv_bag.audit import audit
from inv_bag.bagdata import RunData
from inv_core import PlantParams, control_input
from inv_core.defaults import DEFAULT_GAIN, DEFAULT_TS
from inv_sim.grid import GridProfileConfig
from inv_sim.simulator import Simulator

RUN = 11
START = 20                   # the admitted setpoint's switch step
REF = (500.0, 0.0)           # admitted from the origin under the shipped gain (reference bag)
CERT = 'cert-A'


def _generate(n=600, late_p=0.15, seed=3, doctor=None, with_held=False):
    """A real-time run with late commands; ``doctor(k, u) -> u`` alters a command."""
    params = PlantParams()
    gain = np.asarray(DEFAULT_GAIN, dtype=float).reshape(2, 2)
    sim = Simulator(params, DEFAULT_TS, (0.0, 0.0),
                    GridProfileConfig(kind='random_walk', vg=110.0, sigma=0.3, seed=seed),
                    run_id=RUN)
    rng = np.random.default_rng(seed)
    meas = {k: [] for k in ('step', 'run_id', 'p', 'q', 'vg', 'log_ns')}
    cmd = {k: [] for k in ('step', 'run_id', 'u_p', 'u_q', 'u_mag', 'p_ref', 'q_ref', 'cert',
                           'log_ns')}
    truth = {k: [] for k in ('step', 'run_id', 'vg', 'u_mag', 'u_min', 'u_max', 'violation',
                             'cert', 'log_ns')}
    arrivals = []            # (arrival tick, step, u_p, u_q, cert)
    late = 0
    held = []                # (tick k, step j of the command applied)
    for k in range(n):
        md = sim.measurement()
        for key, v in zip(('step', 'run_id', 'p', 'q', 'vg', 'log_ns'),
                          (k, RUN, md.p, md.q, md.vg, k * 10**6)):
            meas[key].append(v)
        ref, cert = (REF, CERT) if k >= START else ((0.0, 0.0), '')
        u = control_input(params, (md.p, md.q), ref, md.vg ** 2, gain)
        u = (float(u[0]), float(u[1]))
        if doctor is not None:
            u = doctor(k, u, md.vg)
        for key, v in zip(cmd, (k, RUN, u[0], u[1], math.hypot(*u) / md.vg, ref[0], ref[1],
                                cert, k * 10**6 + 1)):
            cmd[key].append(v)
        # on time (arrives before tick k) or late by 1..3 ticks
        delay = int(rng.integers(1, 4)) if rng.random() < late_p else 0
        arrivals.append((k + delay, k, u[0], u[1], cert))
        ready = [a for a in arrivals if a[0] <= k]
        if not ready:
            continue         # nothing has arrived yet: the simulator holds (no truth)
        _, j, up, uq, c = max(ready, key=lambda a: a[1])
        late += int(j != k)
        held.append((k, j))
        t = sim.apply(up, uq)
        for key, v in zip(truth, (k, RUN, t.vg, t.u_mag, params.u_min, params.u_max,
                                  t.violation, c, k * 10**6 + 2)):
            truth[key].append(v)
    run = RunData()
    for name, cols in (('meas', meas), ('cmd', cmd), ('truth', truth)):
        arrs = {}
        for key, v in cols.items():
            dtype = (object if key == 'cert' else np.int64 if key in ('step', 'run_id', 'log_ns')
                     else bool if key == 'violation' else float)
            arrs[key] = np.array(v, dtype=dtype)
        setattr(run, name, arrs)
    run.acks = [{'id': CERT, 'accepted': True, 'step': START, 'run_id': RUN, 'reason': '',
                 'p': REF[0], 'q': REF[1], 'certificate': None}]
    return (run, params, gain, late, held) if with_held else (run, params, gain, late)


def _audit(run, params, gain):
    return audit(run, params=params, gain=gain)


def test_a_run_with_late_commands_audits_clean_and_counts_them():
    run, params, gain, late = _generate()
    assert late > 30, 'the generated run must have late steps to be a test'
    assert not run.truth['violation'].any()
    rep = _audit(run, params, gain)
    text = str(rep)
    assert rep.ok, text
    assert rep.late_steps == late                       # every late step found, no more
    assert rep.applied_on_time + rep.late_steps == len(run.truth['step'])
    assert f'{late} late' in text and 'outside the proof' in text
    assert 'audit: PASSED' in text


def test_a_lockstep_like_run_has_no_late_steps():
    run, params, gain, late = _generate(late_p=0.0)
    rep = _audit(run, params, gain)
    assert late == 0 and rep.ok and rep.late_steps == 0, str(rep)
    assert rep.applied_on_time == len(run.truth['step'])


def _push_over_u_max(at_step, by=0.2):
    def doctor(k, u, vg):
        if k != at_step:
            return u
        scale = (PlantParams().u_max + by) * vg / math.hypot(*u)
        return (u[0] * scale, u[1] * scale)
    return doctor


def test_a_real_violation_fails_with_step_limit_and_certificate():
    at = 300
    run, params, gain, _ = _generate(late_p=0.0, doctor=_push_over_u_max(at))
    rep = _audit(run, params, gain)
    text = str(rep)
    assert not rep.ok, text
    chk = rep.checks['true U of every applied command (from truth, commands, measurements)']
    assert len(chk.failures) == 1, chk.failures
    f = chk.failures[0]
    assert f'run {RUN} step {at}:' in f and f'upper limit u_max = {params.u_max:g} V' in f
    assert CERT in f and 'on time' in f
    assert 'audit: FAILED' in text


def test_a_violation_by_a_held_late_command_fails_and_says_it_was_late():
    _run, _p, _g, _late, held = _generate(with_held=True)
    # a command j that was applied only late (at a step k > j, never at its own step):
    # the arrival pattern does not depend on the command values, so doctoring j keeps it
    on_time = {k for k, j in held if k == j}
    j, k = next((j, k) for k, j in held if k > j >= START + 5 and j not in on_time)
    run, params, gain, _ = _generate(doctor=_push_over_u_max(j, by=2.0))
    rep = _audit(run, params, gain)
    chk = rep.checks['true U of every applied command (from truth, commands, measurements)']
    assert not rep.ok
    f = next((f for f in chk.failures if f.startswith(f"run {RUN} step {k}:")), chk.failures)
    assert f'the command of step {j}, late by {k - j} steps (outside the proof)' in f
    assert 'upper limit' in f and CERT in f


def test_a_truth_no_recorded_command_explains_fails():
    run, params, gain, _ = _generate(late_p=0.0)
    i = 250
    run.truth['u_mag'][i] += 1e-3           # the simulator applied something not recorded
    rep = _audit(run, params, gain)
    text = str(rep)
    assert not rep.ok
    assert f'run {RUN} step {int(run.truth["step"][i])}' in text
    assert 'not in the recording' in text


@pytest.mark.parametrize('late_p', [0.05, 0.3])
def test_late_step_count_matches_the_generator(late_p):
    run, params, gain, late = _generate(late_p=late_p, seed=7)
    rep = _audit(run, params, gain)
    assert rep.ok and rep.late_steps == late, str(rep)


def _late_setpoint(run, params, gain, x_ref):
    """The run's setpoint planned for START - 1 but applied (acknowledged) at START, its
    certificate the controller's re-verification for ``x_ref``."""
    from inv_certificate import certify
    i = int(np.flatnonzero(run.meas['step'] == START)[0])
    x = (float(run.meas['p'][i]), float(run.meas['q'][i]))
    cert = certify(params, x_ref, x, gain, ts=DEFAULT_TS, mode='sampled')
    run.decisions = [{'scheduled': True, 'certificate': cert, 'cert_id': CERT,
                      'start_step': START - 1}]
    run.acks[0]['certificate'] = cert
    return cert


def test_a_setpoint_applied_late_is_recertified_from_the_recorded_state():
    run, params, gain, _ = _generate(late_p=0.0)
    assert _late_setpoint(run, params, gain, REF).admitted
    rep = _audit(run, params, gain)
    assert rep.ok, str(rep)
    assert 'applied late at step' in str(rep)


def test_a_late_application_the_recorded_state_does_not_certify_fails():
    run, params, gain, _ = _generate(late_p=0.0)
    assert not _late_setpoint(run, params, gain, (900.0, 100.0)).admitted  # steady-inadmissible
    rep = _audit(run, params, gain)
    assert not rep.ok
    assert f'applied at step {START}: not certified from the state of step {START}' in str(rep)


def _with_policy(run, timing):
    """The run as a recorder keeps it with the simulator's /diagnostics of ``timing``."""
    run.diagnostics = [{'level': 0, 'name': '/inverter/sim: real time', 'message': '',
                        'values': {'timing': timing, 'steps': '0'}, 'log_ns': 0}]
    return run


def test_the_audit_labels_a_hold_session_and_its_late_steps_pass_as_outside_the_proof():
    run, params, gain, late = _generate()
    rep = _audit(_with_policy(run, 'hold'), params, gain)
    text = str(rep)
    assert rep.ok and rep.timing == 'hold' and rep.late_steps == late, text
    assert 'simulator timing: hold' in text and 'studying late controllers' in text, text


def test_timing_wait_with_a_step_that_applied_an_older_command_fails():
    run, params, gain, late = _generate()
    rep = _audit(_with_policy(run, 'wait'), params, gain)
    text = str(rep)
    assert not rep.ok, text
    chk = rep.checks['timing wait: every step applied its own command']
    assert chk.failures == [f'{late} steps applied an older command although the simulator '
                            'recorded timing: wait'], chk.failures
    # the same without late steps: clean, and labelled
    run, params, gain, _ = _generate(late_p=0.0)
    rep = _audit(_with_policy(run, 'wait'), params, gain)
    assert rep.ok and 'simulator timing: wait' in str(rep), str(rep)
