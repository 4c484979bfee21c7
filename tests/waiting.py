"""Bounded waiting for the tests (importable from every test: tests/ is on sys.path): the
suite's own ``inv_core.waiting``, so sources, benches and tests wait the same way."""

from inv_core.waiting import wait_until, wait_while_progressing

__all__ = ['wait_until', 'wait_while_progressing']
