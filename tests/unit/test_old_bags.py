"""Bags in the layout before "One encoding" (old topic /admission/decisions, Certificate with
a json copy, Decision.applied, Setpoint.p_ref/q_ref) are read by the compatibility reader,
or refused with a message that says why.

The old bag is written here with ``mcap_ros2.writer`` from the old schema texts kept in
``tests/data/old_layout_schemas.json`` (not with the project's writer), and its
certificates are real ones from ``inv_certificate.certify``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip('mcap_ros2')

from inv_bag import compat  # noqa: E402
from inv_bag.bagdata import load_run  # noqa: E402
from inv_bag.replay import EXIT_ERROR, EXIT_OK, main as replay_main  # noqa: E402

OLD = json.loads((Path(__file__).parent.parent / 'data' / 'old_layout_schemas.json')
                 .read_text(encoding='utf-8'))
T0 = 1_700_000_000_000_000_000


def _certify(x_ref, mode='sampled'):
    from inv_certificate.certificate import certify
    from inv_core import PlantParams
    from inv_core.defaults import DEFAULT_GAIN, DEFAULT_TS
    return certify(PlantParams(), x_ref, (0.0, 0.0), np.reshape(DEFAULT_GAIN, (2, 2)),
                   ts=DEFAULT_TS, mode=mode)


def _nan(v):
    return math.nan if v is None else float(v)


def _old_cert_msg(cert, cid, start_step, *, json_text=None):
    d = cert.to_dict()
    b = d['binding']
    w = d['witness'] or {}
    return {
        'id': cid, 'admitted': d['admitted'], 'mode': d['mode'], 'x_ref': d['x_ref'],
        'x0': d['x0'], 'start_step': start_step, 'gain': [v for row in d['gain'] for v in row],
        'ts': d['ts'], 'params': d['params'], 'u_min_worst': d['u_min_worst'],
        'u_max_worst': d['u_max_worst'], 'margin_lower': d['margin_lower'],
        'margin_upper': d['margin_upper'],
        'binding_step': -1 if b['step'] is None else b['step'], 'binding_time': _nan(b['time']),
        'binding_vg': b['vg'], 'binding_limit': b['limit'], 'has_witness': bool(w),
        'witness_step': -1 if w.get('step') is None else w['step'],
        'witness_time': _nan(w.get('time')), 'witness_vg': _nan(w.get('vg')),
        'witness_u': _nan(w.get('u')), 'witness_limit': w.get('limit', ''),
        'reason': d['reason'], 'horizon_steps': d['horizon_steps'],
        'tail_bound': d['tail_bound'], 'compute_time_s': d['compute_time_s'],
        'solver_status': list(d['solver_status'] or []),
        'multipliers': [_nan(v) for v in (d['multipliers'] or [])],
        'json': json.dumps(d) if json_text is None else json_text}


def _write_old_bag(path, *, json_text=None):
    from mcap_ros2.writer import Writer
    admitted = _certify((500.0, 0.0))
    rejected = _certify((900.0, 100.0))
    assert admitted.admitted and not rejected.admitted
    with open(path, 'wb') as f:
        w = Writer(f)
        schemas = {name: w.register_msgdef(name, text) for name, text in OLD['schemas'].items()}
        dec = schemas['inv_interfaces/msg/Decision']
        base = {'header': {'stamp': {'sec': 0, 'nanosec': 0}, 'frame_id': ''},
                'mode_requested': '', 'dry_run': False, 'refused': False, 'error': '',
                'has_suggestion': False, 'suggested_p': 0.0, 'suggested_q': 0.0}
        w.write_message('/admission/decisions', dec, dict(
            base, request_seq=1, p_ref_requested=500.0, q_ref_requested=0.0, admitted=True,
            applied=True, certificate=_old_cert_msg(admitted, 'c1', 70, json_text=json_text)),
            log_time=T0, publish_time=T0)
        w.write_message('/admission/decisions', dec, dict(
            base, request_seq=2, p_ref_requested=900.0, q_ref_requested=100.0, admitted=False,
            applied=False, certificate=_old_cert_msg(rejected, 'c2', 0)),
            log_time=T0 + 1, publish_time=T0 + 1)
        w.write_message('/inverter/setpoint', schemas['inv_interfaces/msg/Setpoint'], {
            'header': base['header'], 'p_ref': 500.0, 'q_ref': 0.0, 'start_step': 70,
            'run_id': 3, 'certificate': _old_cert_msg(admitted, 'c1', 70)},
            log_time=T0 + 2, publish_time=T0 + 2)
        w.finish()
    return admitted


def test_an_old_layout_bag_is_read_with_the_new_names(tmp_path):
    path = tmp_path / 'old.mcap'
    admitted = _write_old_bag(path)
    run = load_run(path)
    assert [d['seq'] for d in run.decisions] == [1, 2]
    d1, d2 = run.decisions
    assert d1['scheduled'] is True and d2['scheduled'] is False
    c = d1['certificate']                    # a typed Certificate, not a dict
    assert not isinstance(c, dict) and c.admitted and c.mode == 'sampled'
    # the fields the old message had only in its json copy come from it
    assert c.steady_u_min == pytest.approx(admitted.steady_u_min, abs=0, rel=0)
    assert c.steady_u_max == pytest.approx(admitted.steady_u_max, abs=0, rel=0)
    assert c.u_max_worst == admitted.u_max_worst and tuple(c.x_ref) == (500.0, 0.0)
    assert run.setpoints[0]['p'] == 500.0 and run.setpoints[0]['q'] == 0.0
    assert any('layout before' in n and '/admission/decisions (read as /inverter/decisions)'
               in n for n in run.notes), run.notes
    assert run.counts.get('/admission/decisions') == 2       # counts keep the names as written


def test_an_old_layout_bag_recertifies_and_says_how_it_was_read(tmp_path, capsys):
    path = tmp_path / 'old.mcap'
    _write_old_bag(path)
    assert replay_main([str(path), '--recertify']) == EXIT_OK
    out = capsys.readouterr().out
    assert 'compatibility reader' in out and '/admission/decisions' in out
    assert 'recertify: 2 certified decisions re-run, 0 mismatches' in out
    assert 'recertify: PASSED' in out


def test_an_old_bag_that_cannot_be_translated_is_refused_with_the_reason(tmp_path, capsys):
    path = tmp_path / 'broken.mcap'
    _write_old_bag(path, json_text='{not json')
    assert replay_main([str(path), '--recertify']) == EXIT_ERROR
    err = capsys.readouterr().err
    assert str(path) in err and 'json copy does not parse' in err and "'c1'" in err


def test_compat_names():
    assert compat.canonical_topic('/admission/decisions') == '/inverter/decisions'
    assert compat.canonical_topic('/inv2/decisions') == '/inv2/decisions'
    assert compat.layout_note(['/inverter/decisions'], False) is None
    assert compat.layout_note(['/admission/decisions'], False) is None   # no json: new layout
    assert 'json copy' in compat.layout_note(['/inverter/decisions'], True)
    with pytest.raises(compat.OldLayoutError, match='neither'):
        compat.decision_scheduled(object())
