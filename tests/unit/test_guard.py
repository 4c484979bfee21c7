"""The last-resort guard of node callbacks (inv_ros.guard): an error is logged and answered
by the fallback; during shutdown an error or Ctrl-C inside a callback ends it quietly."""

from __future__ import annotations

import pytest

from inv_ros.guard import guarded


class _Logger:
    def __init__(self):
        self.lines = []

    def error(self, text, **_kw):
        self.lines.append(text)


class _Context:
    def __init__(self, ok):
        self._ok = ok

    def ok(self):
        return self._ok


class _Node:
    def __init__(self, ok=True):
        self.context = _Context(ok)
        self.logger = _Logger()

    def get_logger(self):
        return self.logger


def _boom(*_a):
    raise RuntimeError('bad thing')


def _interrupt(*_a):
    raise KeyboardInterrupt


def test_an_error_is_logged_and_answered_by_the_fallback():
    node = _Node()
    cb = guarded(node, 'setpoint', _boom, lambda reason, x: ('refused', reason, x))
    out = cb(7)
    assert out[0] == 'refused' and out[2] == 7
    assert 'internal error while handling a setpoint: RuntimeError: bad thing' in out[1]
    assert len(node.logger.lines) == 1 and 'the node stays up' in node.logger.lines[0]


def test_ctrl_c_in_a_callback_propagates_while_the_context_is_up():
    cb = guarded(_Node(ok=True), 'timer', _interrupt)
    with pytest.raises(KeyboardInterrupt):
        cb()


def test_during_shutdown_an_error_or_ctrl_c_ends_the_callback_quietly():
    node = _Node(ok=False)
    assert guarded(node, 'timer', _interrupt)() is None
    assert guarded(node, 'timer', _boom, lambda *a: 'fallback')() is None
    assert node.logger.lines == []                 # no "failed to publish to rosout" noise
