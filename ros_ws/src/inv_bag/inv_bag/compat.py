"""Reading bags written before "One encoding" (the old layout), ROS-free.

What changed (docs/replay.md, docs/nodes.md):

* the decisions topic ``/admission/decisions`` is now ``<namespace>/decisions``
  (``/inverter/decisions`` for the single-inverter suite): topic names are relative to
  the suite's namespace;
* ``Certificate`` carried its content twice, typed fields and a ``json`` copy; now the
  typed fields only, with five more (``steady_u_min``, ``steady_u_max``,
  ``horizon_capped``, ``grid_step``, ``solver``) that the old messages held only in the
  JSON copy;
* ``Decision.applied`` is now ``Decision.scheduled``; ``Setpoint.p_ref/q_ref`` are now
  only ``Setpoint.certificate.x_ref``.

An old bag is still decoded with its *own* schemas (``mcap_ros2`` reads the schema
texts stored in the file), so every old field is there; the functions below give the
reader the new names: :func:`canonical_topic`, :func:`certificate_view`,
:func:`decision_scheduled`, :func:`setpoint_x_ref`. :func:`layout_note` says in one
sentence that a file is in the old layout and how it was read. What cannot be read is
refused with :class:`OldLayoutError`, which says why.
"""

from __future__ import annotations

import json
import math

__all__ = ['OLD_TOPICS', 'OldLayoutError', 'canonical_topic', 'certificate_view',
           'decision_scheduled', 'layout_note', 'setpoint_x_ref']

#: Old topic name -> its name now.
OLD_TOPICS = {'/admission/decisions': '/inverter/decisions'}

#: Certificate fields the old message held only in its JSON copy, with the value meaning
#: "none" in the new message when the JSON does not have them either.
_JSON_ONLY = {'steady_u_min': math.nan, 'steady_u_max': math.nan, 'horizon_capped': False,
              'grid_step': math.nan, 'solver': ''}


class OldLayoutError(ValueError):
    """An old-layout message that the compatibility reader cannot translate."""


def canonical_topic(topic: str) -> str:
    """The topic's name now (old names mapped, others unchanged)."""
    return OLD_TOPICS.get(topic, topic)


class _CertificateView:
    """An old Certificate message with the new message's attribute names.

    Typed fields come from the message; the fields the old message lacked come from its
    ``json`` copy (``None`` there means "none": NaN, '' or False as in the new message).
    """

    def __init__(self, msg) -> None:
        self._msg = msg
        text = getattr(msg, 'json', '') or ''
        try:
            self._json = json.loads(text) if text else {}
        except ValueError as exc:
            raise OldLayoutError(f'old-layout certificate {getattr(msg, "id", "?")!r}: its '
                                 f'json copy does not parse ({exc})') from None
        if not isinstance(self._json, dict):
            raise OldLayoutError(f'old-layout certificate {getattr(msg, "id", "?")!r}: its '
                                 'json copy is not an object')

    def __getattr__(self, name):
        if name.startswith('_'):
            raise AttributeError(name)
        if hasattr(self._msg, name):
            return getattr(self._msg, name)
        if name in _JSON_ONLY:
            v = self._json.get(name)
            return _JSON_ONLY[name] if v is None else v
        raise AttributeError(f'old-layout certificate has no field {name!r}')


def certificate_view(msg):
    """A decoded Certificate message as the new layout names it (itself if it is new)."""
    return _CertificateView(msg) if hasattr(msg, 'json') else msg


def decision_scheduled(msg) -> bool:
    """``Decision.scheduled`` (``applied`` in the old layout)."""
    if hasattr(msg, 'scheduled'):
        return bool(msg.scheduled)
    if hasattr(msg, 'applied'):
        return bool(msg.applied)
    raise OldLayoutError('a Decision with neither "scheduled" nor "applied": not a Decision '
                         'of this suite, old or new')


def setpoint_x_ref(msg) -> tuple[float, float]:
    """The setpoint [P, Q] of a Setpoint message (``p_ref/q_ref`` in the old layout)."""
    x_ref = list(getattr(msg.certificate, 'x_ref', ()))
    if len(x_ref) == 2:
        return float(x_ref[0]), float(x_ref[1])
    if hasattr(msg, 'p_ref') and hasattr(msg, 'q_ref'):
        return float(msg.p_ref), float(msg.q_ref)
    raise OldLayoutError(f'a Setpoint whose certificate has x_ref = {x_ref} and no '
                         'p_ref/q_ref: its setpoint cannot be read')


def layout_note(topics, certificate_has_json: bool) -> str | None:
    """One sentence saying a recording is in the old layout and how it was read, or None.

    Parameters
    ----------
    topics : iterable of str
        The recording's topic names as written.
    certificate_has_json : bool
        The recording's Certificate schema has the old ``json`` field.
    """
    if not certificate_has_json:     # the one sure sign of the old message layout
        return None
    old = sorted(t for t in set(topics) if t in OLD_TOPICS)
    what = [', '.join(f'{t} (read as {OLD_TOPICS[t]})' for t in old)] if old else []
    what.append('Certificate with a json copy (fields the old message lacked were taken '
                'from it), Decision.applied (now scheduled), Setpoint.p_ref/q_ref (now '
                'certificate.x_ref)')
    return ('recorded in the layout before "One encoding": ' + '; '.join(what)
            + ': read with the compatibility reader (inv_bag.compat)')
