"""Load a recorded run into arrays, with an independent decoder (mcap_ros2).

The suite writes the bag with its own writer (:mod:`inv_bag.mcap_bag`);
reading it back here goes through ``mcap_ros2.decoder``, which parses the
ros2msg schema texts stored in the file, so the check does not trust our
writer's view of the types.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from inv_auth.signed import SETPOINT_WINDOW, SetpointFields, read_fields
from inv_bag.compat import (OldLayoutError, canonical_topic, certificate_view,
                            decision_scheduled, layout_note, setpoint_x_ref)
from inv_bag.split_bag import bag_files
from inv_ros.conversions import certificate_from_msg
from inv_ros.topics import DECISIONS, MEASUREMENT, WRITE_WINDOW, qualified, suite_topics

__all__ = ['RunData', 'load_run', 'load_runs', 'suite_namespaces', 'topic_messages']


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
    # a SunSpec driver's write_window (docs/device.md): dicts with 'run_id', 'step' (of the
    # poll it was published after), 'window_steps', 'reference' (None: not known),
    # 'quantisation', 'command' (None, or (x, reference): the command in force under a
    # delay), 'log_ns'; in recorded order
    windows: list = field(default_factory=list)
    # messages their schema does not decode (malformed on the wire), per topic: skipped
    undecodable: dict = field(default_factory=dict)
    counts: dict = field(default_factory=dict)     # topic (as recorded) -> messages
    notes: list = field(default_factory=list)      # how the recording was read (old layout)


def _cert(c):
    """The typed Certificate of a decoded Certificate message (None if it holds none).

    Old-layout messages are read through :func:`inv_bag.compat.certificate_view`; one
    that cannot be translated raises :class:`inv_bag.compat.OldLayoutError`.
    """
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
    """A Setpoint's signed fields (:class:`inv_auth.signed.SetpointFields` names, read by its
    table), key id and signature (or None for a recording made before setpoints were signed)."""
    if not hasattr(m, 'signature'):
        return None
    f = read_fields(SetpointFields, m)
    return {**{n: getattr(f, n) for n in SETPOINT_WINDOW.names()}, 'key_id': m.key_id,
            'signature': bytes(m.signature)}


def _window(m, log_ns) -> dict:
    """A decoded WriteWindow message as :attr:`RunData.windows` holds it."""
    known = bool(m.reference_known)
    cmd = None
    if bool(getattr(m, 'command_known', False)):
        cmd = (tuple(float(v) for v in m.command_x),
               tuple(float(v) for v in m.command_reference))
    return {'run_id': int(m.run_id), 'step': int(m.step), 'window_steps': int(m.window_steps),
            'reference': tuple(float(v) for v in m.reference) if known else None,
            'quantisation': tuple(float(v) for v in m.quantisation), 'command': cmd,
            'log_ns': int(log_ns)}


def _decoded(path, topics=None, undecodable=None):
    """(channel, message, decoded) of every message of one recording, file after file
    (only ``topics``, if given). A message its own schema does not decode (a malformed
    one the recorder took as it came off the wire) is skipped and counted per topic in
    ``undecodable``."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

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


def topic_messages(path, topic: str) -> list:
    """Every message of ``topic`` in a recording, decoded with the bag's own schema (the
    message definition stored in the bag, not the installed one), in recorded order;
    a message its schema does not decode is left out."""
    return [m for _channel, _message, m in _decoded(path, [topic])]


def suite_namespaces(topics) -> list:
    """The namespaces of the inverter suites whose topics are among ``topics`` (sorted).

    A suite is recognised by its measurement or decisions topic (old names mapped first):
    ``['/inverter']`` for a single-suite bag, one per inverter for a fleet bag.
    """
    out = set()
    for t in topics:
        ns, _, name = canonical_topic(t).rpartition('/')
        if name in (MEASUREMENT, DECISIONS):
            out.add(ns or '/')
    return sorted(out)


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
        return _load_runs(path, [namespace])[namespace]
    except OldLayoutError as exc:
        raise OldLayoutError(f'{path}: {exc}') from None


def load_runs(path, namespaces) -> dict:
    """``{namespace: RunData}``: every suite of ``namespaces`` decoded in one pass over the
    recording (each as :func:`load_run` with that namespace gives it; the file is read and
    decompressed once, not once per suite).

    Raises
    ------
    inv_bag.compat.OldLayoutError
        As :func:`load_run`.
    """
    try:
        return _load_runs(path, list(namespaces))
    except OldLayoutError as exc:
        raise OldLayoutError(f'{path}: {exc}') from None


class _Columns:
    """One suite's run being decoded: its per-topic columns and message lists."""

    def __init__(self) -> None:
        self.cols = {'meas': {k: [] for k in ('step', 'run_id', 'p', 'q', 'vg', 'log_ns')},
                     'cmd': {k: [] for k in ('step', 'run_id', 'u_p', 'u_q', 'u_mag', 'p_ref',
                                             'q_ref', 'cert', 'log_ns')},
                     'truth': {k: [] for k in ('step', 'run_id', 'vg', 'u_mag', 'u_min',
                                               'u_max', 'violation', 'cert', 'log_ns')}}
        self.run = RunData()
        self.old_json = False

    def finish(self) -> RunData:
        run = self.run
        note = layout_note(run.counts, self.old_json)
        if note is not None:
            run.notes.append(note)
        for name, c in self.cols.items():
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


def _load_runs(path, namespaces) -> dict:
    """``namespaces``: a list of suite namespaces, or ``[None]`` (every topic, one run)."""
    runs = {ns: _Columns() for ns in namespaces}
    with_json = ('decisions', 'setpoint', 'setpoint_ack')
    topics = None
    route = {}                                   # topic -> its suite's columns
    if None not in runs:
        for ns in namespaces:
            route.update({t: runs[ns] for t in suite_topics(ns)})
            route[qualified(ns, WRITE_WINDOW)] = runs[ns]      # a device's driver
        # and the shared /diagnostics, of which each suite keeps its own statuses
        topics = list(route) + ['/diagnostics']
    undecodable = {}
    for channel, message, m in _decoded(path, topics, undecodable):
        if channel.topic == '/diagnostics':
            for ds in m.status:
                dest = runs.get(None) or runs.get(ds.hardware_id)
                if dest is None:
                    continue
                lv = ds.level
                dest.run.diagnostics.append({
                    'level': lv[0] if isinstance(lv, (bytes, bytearray)) else int(lv),
                    'name': ds.name, 'message': ds.message,
                    'values': {kv.key: kv.value for kv in ds.values},
                    'log_ns': message.log_time})
            for dest in runs.values():     # every suite saw the shared topic
                dest.run.counts[channel.topic] = dest.run.counts.get(channel.topic, 0) + 1
            continue
        dest = runs[None] if None in runs else route[channel.topic]
        _collect(dest, channel, message, m, with_json)
    for t, n in undecodable.items():
        for dest in ((runs[None],) if None in runs else
                     ((route[t],) if t in route else runs.values())):
            dest.run.undecodable[t] = dest.run.undecodable.get(t, 0) + n
    return {ns: c.finish() for ns, c in runs.items()}


def _collect(dest: _Columns, channel, message, m, with_json) -> None:
    """Add one decoded message of a suite topic to its run."""
    run, cols = dest.run, dest.cols
    run.counts[channel.topic] = run.counts.get(channel.topic, 0) + 1
    # by relative name, whatever the suite's namespace (old names mapped first)
    t = canonical_topic(channel.topic).rsplit('/', 1)[-1]
    if t in with_json and not dest.old_json:
        dest.old_json = hasattr(m.certificate, 'json')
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
    elif t == 'setpoint_ack':
        run.acks.append({'id': m.certificate_id, 'accepted': m.accepted,
                         'step': m.applied_step, 'run_id': m.run_id, 'reason': m.reason,
                         'p': m.p_ref, 'q': m.q_ref,
                         'certificate': _cert(m.certificate),
                         'plan_phase': str(getattr(m, 'plan_phase', ''))})
    elif t == WRITE_WINDOW:
        run.windows.append(_window(m, message.log_time))
    elif t == 'setpoint':
        p, q = setpoint_x_ref(m)
        run.setpoints.append({'p': p, 'q': q,
                              'start_step': m.start_step, 'run_id': m.run_id,
                              'cert_id': m.certificate.id,
                              'certificate': _cert(m.certificate),
                              'segments': _segments(m),
                              'auth': _setpoint_auth(m)})
