"""The audit of a delayed SunSpec device's write (``inv_bag.reproof.delayed_write``).

Under one period of computation delay the state at the switch does not determine the loop:
the command in force does too. The driver proves a write over its window from the poll's
snapshot (the state, and the command in force on ``write_window``); the audit re-proves it
from the recorded measurement of that poll and the recorded write_window message of that
poll. A run is built here as the driver records it: the measurement of the poll, the
write_window message of that poll (its command in force), the driver's certificate proved as
the driver calls ``certify_window`` (``inv_driver.setpoint_check`` -> ``reverify_window``),
round-tripped through the SetpointAck message as a bag holds it. A clean run audits clean;
every altered record (the message removed, of another step, without the command, the command,
the reference or the state altered, a window shorter than the one measured) is a failure
that says why. The undelayed device write needs no write_window message (unchanged).
"""

from __future__ import annotations

import copy

import numpy as np
import pytest

from inv_bag.audit import audit
from inv_bag.bagdata import RunData
from inv_certificate import GridEnvelope
from inv_certificate.window import CommandInForce, certify_window
from inv_core import PlantParams
from inv_core.defaults import DEFAULT_GAIN, DEFAULT_TS

RUN = 5
POLL = 1200                       # session step of the poll the write was re-verified from
WINDOW = 50
Q = (0.005, 0.005)                # the snapshot's quantisation (Sn_SF -2)
X = (400.02, -100.01)             # the snapshot's state: one period after ...
CMD_X = (399.3, -99.85)           # ... the state its command in force was computed from
REF = (400.0, -100.0)             # 704's reference, the command's too
TARGET = (700.0, -150.0)
VG = 110.013
ENV = GridEnvelope(VG, 20.0, 0, 0.01 + 0.5e-4 * 2 ** 0.5)   # the driver's, at the poll
CHECK = 'applied setpoints took effect at their start_step'
DECISIONS = "a delayed device's decisions re-proved from their poll's write_window"


def _roundtrip(cert):
    """The certificate as a bag holds it: through the SetpointAck message and back."""
    from inv_interfaces.msg import SetpointAck
    from inv_ros.conversions import certificate_from_msg, certificate_to_msg
    msg = SetpointAck()
    certificate_to_msg(cert, msg.certificate, cert_id='c-1/verified', start_step=POLL)
    return certificate_from_msg(msg.certificate)


def _driver_cert(*, delay=True, x=X):
    params = PlantParams()
    gain = np.asarray(DEFAULT_GAIN, dtype=float).reshape(2, 2)
    kw = dict(delay=1, command=CommandInForce(CMD_X, REF, Q)) if delay else {}
    cert = certify_window(params, TARGET, x, REF, gain, ts=DEFAULT_TS, steps=WINDOW,
                          quantisation=Q, mode='sampled', envelope=ENV, **kw)
    assert cert.admitted, f'the test\'s write must be admitted by the driver: {cert.reason}'
    return _roundtrip(cert)


def _window(step=POLL, command=(CMD_X, REF), reference=REF, steps=WINDOW):
    return {'run_id': RUN, 'step': step, 'window_steps': steps, 'reference': reference,
            'quantisation': Q, 'command': command, 'log_ns': 0}


def _run(*, delay=True, windows=None):
    """A delayed device's run as recorded: polls around POLL, the admission's decision, the
    driver's acknowledgement of its write (its re-verification certificate)."""
    cert = _driver_cert(delay=delay)
    run = RunData()
    steps = np.arange(POLL - 100, POLL + 101, 20, dtype=np.int64)
    run.meas = {'step': steps, 'run_id': np.full(len(steps), RUN, dtype=np.int64),
                'p': np.where(steps == POLL, X[0], 400.0), 'q': np.where(steps == POLL, X[1],
                                                                      -100.0),
                'vg': np.where(steps == POLL, VG, 110.0),
                'log_ns': steps * 10**6}
    run.decisions = [{'seq': 1, 'p': TARGET[0], 'q': TARGET[1], 'scheduled': True,
                      'certificate': cert, 'cert_id': 'c-1', 'start_step': POLL - 60}]
    run.acks = [{'id': 'c-1', 'accepted': True, 'step': POLL, 'run_id': RUN, 'reason': '',
                 'p': TARGET[0], 'q': TARGET[1], 'certificate': cert, 'plan_phase': ''}]
    run.windows = [_window(POLL - 20), _window()] if windows is None else windows
    return run


def test_a_delayed_device_write_audits_clean_from_its_poll_and_command_in_force():
    rep = audit(_run())
    text = str(rep)
    assert rep.ok, text
    assert rep.checks[CHECK].checked == 1, text
    assert 're-proved here over its window of 50 periods from the recorded poll and its ' \
           'command in force' in text, text
    assert rep.checks[DECISIONS].checked == 1 and rep.checks[DECISIONS].ok, text


@pytest.mark.parametrize('what, says', [
    ('not recorded', "no recorded measurement of its window's state and V_G"),
    ('no message', 'no recorded write_window message of the poll of step 1200'),
])
def test_a_delayed_decision_without_its_poll_or_its_message_is_a_failure(what, says):
    """The admission's decision re-proved from its poll (the recorded measurement of its
    window's state and V_G) and that poll's write_window message."""
    run = _run()
    if what == 'not recorded':       # proved from a state the bag does not hold
        run.decisions[0] = {**run.decisions[0], 'certificate': _driver_cert(x=(400.5, -100.0))}
    else:
        run.windows = [w for w in run.windows if w['step'] != POLL]
    fails = audit(run).checks[DECISIONS].failures
    assert len(fails) == 1 and fails[0].startswith('c-1: ') and says in fails[0], fails


def _altered(what):
    run = _run()
    if what == 'no message':
        run.windows = [w for w in run.windows if w['step'] != POLL]
    elif what == 'another step':
        run.windows = [_window(POLL - 20), _window(POLL + 20)]
    elif what == 'no command':
        run.windows = [_window(POLL - 20), _window(command=None)]
    elif what == 'command altered':
        run.windows = [_window(command=((CMD_X[0] + 30.0, CMD_X[1]), REF))]
    elif what == 'command reference altered':
        run.windows = [_window(command=(CMD_X, (REF[0] + 20.0, REF[1])))]
    elif what == 'reference altered':
        run.windows = [_window(reference=(REF[0] + 20.0, REF[1]))]
    elif what == 'reference unknown':
        run.windows = [_window(reference=None)]
    elif what == 'window longer':
        run.windows = [_window(steps=WINDOW + 10)]
    elif what == 'state altered':
        run.meas = copy.deepcopy(run.meas)
        run.meas['p'][run.meas['step'] == POLL] += 25.0
    elif what == 'vg altered':
        run.meas = copy.deepcopy(run.meas)
        run.meas['vg'][run.meas['step'] == POLL] += 0.5
    return run


@pytest.mark.parametrize('what, says', [
    ('no message', 'no recorded write_window message of the poll of step 1200'),
    ('another step', 'no recorded write_window message of the poll of step 1200'),
    ('no command', 'carries no command in force'),
    ('command altered', 'its command in force'),
    ('command reference altered', 'its command in force'),
    ('reference altered', 'its command in force'),
    ('reference unknown', 'its command in force'),
    ('window longer', 'the driver measured 60 at the poll of step 1200'),
    ('state altered', 'its command in force'),
    ('vg altered', 'step 1200'),
])
def test_an_altered_record_of_a_delayed_write_is_a_failure_that_says_why(what, says):
    rep = audit(_altered(what))
    fails = rep.checks[CHECK].failures
    assert not rep.ok and len(fails) == 1, f'{what}: not flagged:\n{rep}'
    assert 'c-1: a device write under a delay, re-verified from the poll of step 1200' \
        in fails[0] and says in fails[0], f'{what}: {fails[0]}'


def test_an_undelayed_device_write_needs_no_write_window_message():
    run = _run(delay=False, windows=[])
    rep = audit(run)
    assert rep.ok, str(rep)
    assert 'applied late at step 1200' in str(rep), str(rep)


def _vg_run(before, after):
    """The run with V_G ``before`` at the polls before POLL and ``after`` at those after."""
    run = _run()
    s = run.meas['step']
    run.meas = {**run.meas, 'vg': np.where(s < POLL, before, np.where(s > POLL, after, VG))}
    return run


@pytest.mark.parametrize('before, after, flagged', [
    (110.013, 110.013, False),        # V_G held at the poll's
    (110.3, 110.013, False),          # moved before the poll: not the certificate's premise
    (110.013, VG + 0.45, True),       # 20 steps after the poll: 0.45 V > 0.4 V + 2 e
])
def test_a_device_certificate_s_envelope_is_checked_from_the_poll_it_was_proved_from(
        before, after, flagged):
    """``envelope_flags``: a write window's envelope (``j = W``) anchored at the recorded poll of
    the window's state (not ``W`` steps before the decision's start step)."""
    from inv_bag.audit import envelope_flags
    got = envelope_flags(_vg_run(before, after))
    assert got == (['c-1'] if flagged else []), \
        f'V_G {before} V before the poll, {after} V after it: flags {got}'
