"""Load a recorded run into arrays, with an independent decoder (mcap_ros2).

The suite writes the bag with its own writer (:mod:`inv_bag.mcap_bag`);
reading it back here goes through ``mcap_ros2.decoder``, which parses the
ros2msg schema texts stored in the file, so the check does not trust our
writer's view of the types.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from inv_bag.compat import (OldLayoutError, canonical_topic, certificate_view,
                            decision_scheduled, layout_note, setpoint_x_ref)

__all__ = ['RunData', 'load_run']


@dataclass
class RunData:
    """Per-topic arrays of one run (steps as int64, values as float64)."""

    meas: dict = field(default_factory=dict)       # step, run_id, p, q, vg, log_ns
    cmd: dict = field(default_factory=dict)        # step, run_id, u_p, u_q, u_mag, p_ref, q_ref, cert
    truth: dict = field(default_factory=dict)      # step, run_id, vg, u_mag, violation, cert
    # dicts; 'certificate' is an inv_certificate.Certificate (or None), its message-level
    # id and start_step are 'cert_id' and 'start_step'
    decisions: list = field(default_factory=list)
    acks: list = field(default_factory=list)       # 'certificate': the controller's re-verification
    setpoints: list = field(default_factory=list)
    # /diagnostics: dicts with 'level' (0 OK, 1 WARN, 2 ERROR), 'name', 'message', 'values'
    diagnostics: list = field(default_factory=list)
    # messages their schema does not decode (malformed on the wire), per topic: skipped
    undecodable: dict = field(default_factory=dict)
    counts: dict = field(default_factory=dict)     # topic (as recorded) -> messages
    notes: list = field(default_factory=list)      # how the recording was read (old layout)


def _cert(c):
    """The typed Certificate of a decoded Certificate message (None if it holds none).

    Old-layout messages are read through :func:`inv_bag.compat.certificate_view`; one
    that cannot be translated raises :class:`inv_bag.compat.OldLayoutError`.
    """
    from inv_ros.conversions import certificate_from_msg
    if not c.mode:
        return None
    view = certificate_view(c)
    try:
        return certificate_from_msg(view)
    except OldLayoutError:
        raise
    except ValueError:
        return None


def _segments(m) -> tuple:
    """A message's plan segments ((start_step, (p, q)), ...); () for none or older bags."""
    return tuple((int(g.start_step), (float(g.p_ref), float(g.q_ref)))
                 for g in (getattr(m, 'segments', None) or ()))


def _request_auth(m, log_ns):
    """The request's signed fields and signature as a Decision recorded them (or None for
    a recording made before requests were signed)."""
    if not hasattr(m, 'signature'):
        return None
    return {'p_ref': m.p_ref_requested, 'q_ref': m.q_ref_requested, 'mode': m.mode_requested,
            'plan': bool(getattr(m, 'plan_requested', False)), 'dry_run': m.dry_run,
            'namespace': m.target_namespace, 'nonce': bytes(m.nonce), 'stamp_ns': m.stamp_ns,
            'key_id': m.key_id, 'signature': bytes(m.signature), 'auth_code': m.auth_code,
            'signer': m.signer, 'received_ns': int(log_ns),
            # a fleet reservation op (docs/security.md §4b); '' / absent: a request
            'reservation_op': str(getattr(m, 'reservation_op', '')),
            'txn_id': str(getattr(m, 'txn_id', '')), 'switch_time': getattr(m, 'switch_time', 0.0),
            'deadline': getattr(m, 'deadline', 0.0), 'switch_step': getattr(m, 'switch_step', 0)}


def _setpoint_auth(m):
    """A Setpoint's signed fields (inv_auth.setpoint_auth.SetpointFields names), key id and
    signature (or None for a recording made before setpoints were signed)."""
    if not hasattr(m, 'signature'):
        return None
    c = m.certificate
    segs = tuple((int(s.start_step), float(s.p_ref), float(s.q_ref)) for s in m.segments)
    return {'namespace': m.target_namespace, 'pairing_token': m.pairing_token,
            'certificate_id': c.id, 'admitted': bool(c.admitted), 'run_id': int(m.run_id),
            'start_step': int(m.start_step),
            'segments': segs or ((0, float(c.x_ref[0]), float(c.x_ref[1])),),
            'plan': bool(segs), 'gain': tuple(c.gain), 'ts': float(c.ts),
            'params': tuple(float(getattr(c.params, n)) for n in
                            ('r', 'l', 'omega', 'vg_min', 'vg_max', 'u_min', 'u_max')),
            'request_key_id': m.request_key_id, 'request_nonce': bytes(m.request_nonce),
            'sequence': int(m.sequence), 'stamp_ns': int(m.stamp_ns), 'key_id': m.key_id,
            'signature': bytes(m.signature)}


def _decoded(path, topics=None, undecodable=None):
    """(channel, message, decoded) of every message of one recording, file after file
    (only ``topics``, if given). A message its own schema does not decode (a malformed
    one the recorder took as it came off the wire) is skipped and counted per topic in
    ``undecodable``."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    from inv_bag.split_bag import bag_files
    factory = DecoderFactory()
    for f_path in bag_files(path):
        with open(f_path, 'rb') as f:
            reader = make_reader(f)
            decoders = {}                      # schema id -> decode function
            for schema, channel, message in reader.iter_messages(topics=topics):
                key = schema.id if schema is not None else None
                if key not in decoders:
                    decoders[key] = factory.decoder_for(channel.message_encoding, schema)
                try:
                    m = decoders[key](message.data)
                except Exception:  # noqa: BLE001  any decoder failure: not this run's data
                    if undecodable is not None:
                        undecodable[channel.topic] = undecodable.get(channel.topic, 0) + 1
                    continue
                yield channel, message, m


def load_run(path, namespace=None) -> RunData:
    """Decode every suite topic of a recording (new or old layout, see inv_bag.compat).

    Parameters
    ----------
    path : path or sequence of paths
        One ``.mcap``, the directory of a split recording, or its files in order
        (see :func:`inv_bag.split_bag.bag_files`).
    namespace : str, optional
        Only the suite in this namespace (a fleet bag holds one suite per inverter), and
        of ``/diagnostics`` only its statuses (``hardware_id`` = the namespace).

    Raises
    ------
    inv_bag.compat.OldLayoutError
        An old-layout message the compatibility reader cannot translate (names the file).
    """
    try:
        return _load_run(path, namespace)
    except OldLayoutError as exc:
        raise OldLayoutError(f'{path}: {exc}') from None


def _load_run(path, namespace=None) -> RunData:
    cols = {'meas': {k: [] for k in ('step', 'run_id', 'p', 'q', 'vg', 'log_ns')},
            'cmd': {k: [] for k in ('step', 'run_id', 'u_p', 'u_q', 'u_mag', 'p_ref', 'q_ref',
                                    'cert', 'log_ns')},
            'truth': {k: [] for k in ('step', 'run_id', 'vg', 'u_mag', 'u_min', 'u_max',
                                      'violation', 'cert', 'log_ns')}}
    run = RunData()
    old_json = False
    with_json = ('decisions', 'setpoint', 'setpoint_ack')
    topics = None
    if namespace is not None:
        from inv_ros.topics import suite_topics
        # and the shared /diagnostics, of which only this suite's statuses are kept
        topics = list(suite_topics(namespace)) + ['/diagnostics']
    for channel, message, m in _decoded(path, topics, run.undecodable):
        run.counts[channel.topic] = run.counts.get(channel.topic, 0) + 1
        # by relative name, whatever the suite's namespace (old names mapped first)
        t = canonical_topic(channel.topic).rsplit('/', 1)[-1]
        if t in with_json and not old_json:
            old_json = hasattr(m.certificate, 'json')
        if t == 'measurement':
            c = cols['meas']
            for k, v in (('step', m.step), ('run_id', m.run_id), ('p', m.p), ('q', m.q),
                         ('vg', m.vg), ('log_ns', message.log_time)):
                c[k].append(v)
        elif t == 'command':
            c = cols['cmd']
            for k, v in (('step', m.step), ('run_id', m.run_id), ('u_p', m.u_p),
                         ('u_q', m.u_q), ('u_mag', m.u_mag), ('p_ref', m.p_ref),
                         ('q_ref', m.q_ref), ('cert', m.certificate_id),
                         ('log_ns', message.log_time)):
                c[k].append(v)
        elif t == 'truth':
            c = cols['truth']
            for k, v in (('step', m.step), ('run_id', m.run_id), ('vg', m.vg),
                         ('u_mag', m.u_mag), ('u_min', m.u_min), ('u_max', m.u_max),
                         ('violation', m.violation), ('cert', m.certificate_id),
                         ('log_ns', message.log_time)):
                c[k].append(v)
        elif t == 'decisions':
            run.decisions.append({
                'seq': m.request_seq, 'p': m.p_ref_requested, 'q': m.q_ref_requested,
                'mode': m.mode_requested, 'dry_run': m.dry_run, 'refused': m.refused,
                'error': m.error, 'admitted': m.admitted,
                'scheduled': decision_scheduled(m),
                'certificate': _cert(m.certificate) if not m.refused else None,
                'cert_id': m.certificate.id, 'start_step': int(m.certificate.start_step),
                'suggestion': (m.suggested_p, m.suggested_q) if m.has_suggestion else None,
                'plan_status': str(getattr(m, 'plan_status', '')),
                'segments': _segments(m),
                'envelope_broken': [str(x) for x in getattr(m, 'envelope_broken', ())],
                'log_ns': message.log_time, 'auth': _request_auth(m, message.log_time)})
        elif channel.topic == '/diagnostics':
            for ds in m.status:
                if namespace is not None and ds.hardware_id != namespace:
                    continue
                lv = ds.level
                run.diagnostics.append({
                    'level': lv[0] if isinstance(lv, (bytes, bytearray)) else int(lv),
                    'name': ds.name, 'message': ds.message,
                    'values': {kv.key: kv.value for kv in ds.values},
                    'log_ns': message.log_time})
        elif t == 'setpoint_ack':
            run.acks.append({'id': m.certificate_id, 'accepted': m.accepted,
                             'step': m.applied_step, 'run_id': m.run_id, 'reason': m.reason,
                             'p': m.p_ref, 'q': m.q_ref,
                             'certificate': _cert(m.certificate),
                             'plan_phase': str(getattr(m, 'plan_phase', ''))})
        elif t == 'setpoint':
            p, q = setpoint_x_ref(m)
            run.setpoints.append({'p': p, 'q': q,
                                  'start_step': m.start_step, 'run_id': m.run_id,
                                  'cert_id': m.certificate.id,
                                  'certificate': _cert(m.certificate),
                                  'segments': _segments(m),
                                  'auth': _setpoint_auth(m)})
    note = layout_note(run.counts, old_json)
    if note is not None:
        run.notes.append(note)
    for name, c in cols.items():
        arrs = {}
        for k, v in c.items():
            if k == 'cert':
                arrs[k] = np.array(v, dtype=object)
            elif k in ('step', 'run_id', 'log_ns'):
                arrs[k] = np.array(v, dtype=np.int64)
            elif k == 'violation':
                arrs[k] = np.array(v, dtype=bool)
            else:
                arrs[k] = np.array(v, dtype=float)
        setattr(run, name, arrs)
    return run
