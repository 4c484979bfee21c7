"""``./run bench certificate``: exit 0 when it ran, missed targets printed as MISSED with the
figure and the target, 1 only on an error of the code measured, 2 on a usage error; no
solver panic on its output (issue 20, items 3 and 7).

The bench runs here on a small domain (its speed figures are not under test: targets are
set out of reach to make them miss).
"""

from __future__ import annotations

import importlib.util
import io
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def bench(monkeypatch):
    spec = importlib.util.spec_from_file_location('bench_certificate_under_test',
                                                  ROOT / 'bench' / 'bench_certificate.py')
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    full = mod.paper_domain()
    small = full[np.random.default_rng(1).choice(len(full), 60, replace=False)]
    monkeypatch.setattr(mod, 'paper_domain', lambda: small)
    monkeypatch.setattr(mod, '_median_certify', lambda params, gain=None, n=0: 2.5e-4)
    monkeypatch.setattr(mod, 'PAPER_POINTS', 12)
    return mod


def test_missed_targets_are_printed_and_the_exit_status_is_zero(bench, monkeypatch, capfd):
    monkeypatch.setattr(bench, 'MAP_RATIO_TARGET', 1e12)
    monkeypatch.setattr(bench, 'PAPER_TARGET_S', 1e9)          # met on any machine
    out = io.StringIO()
    assert bench.main([], out=out) == 0
    text = out.getvalue()
    assert 'MISSED (certify median: 250 us, target <= 100 us)' in text, text
    assert 'MISSED (map speed-up: ' in text and 'target >= 1e+12 x)' in text, text
    assert '2 target(s) MISSED: certify median: 250 us, target <= 100 us; map speed-up' in text
    assert 'answered by: CLARABEL' in text
    err = capfd.readouterr().err
    assert 'panicked' not in err and 'backtrace' not in err, err


def test_all_targets_met_says_so(bench, monkeypatch):
    monkeypatch.setattr(bench, '_median_certify', lambda params, gain=None, n=0: 5e-5)
    monkeypatch.setattr(bench, 'MAP_RATIO_TARGET', 0.0)
    monkeypatch.setattr(bench, 'PAPER_TARGET_S', 1e9)
    out = io.StringIO()
    assert bench.main([], out=out) == 0
    text = out.getvalue()
    assert 'MISSED' not in text and text.rstrip().endswith('all targets met'), text


def test_a_wrong_decision_is_an_error(bench, monkeypatch):
    real = bench.achievable_mask

    def flipped(*args, **kw):
        m = np.array(real(*args, **kw))
        if m.size > 10:
            m[3] = not m[3]
        return m
    monkeypatch.setattr(bench, 'achievable_mask', flipped)
    out = io.StringIO()
    assert bench.main([], out=out) == 1
    assert 'ERROR: achievable_mask and the certify loop disagree on 1 setpoints' in out.getvalue()


def test_unknown_flag_is_a_usage_error(bench, capsys):
    with pytest.raises(SystemExit) as info:
        bench.main(['--bogus'])
    assert info.value.code == 2
    assert 'unrecognized arguments: --bogus' in capsys.readouterr().err


@pytest.mark.parametrize('figure, target, at_most, words', [
    (1.3e-4, 1e-4, True, 'MISSED (x: 130 us, target <= 100 us)'),
    (0.9e-4, 1e-4, True, 'ok'),
    (50.0, 100.0, False, 'MISSED (x: 50 us, target >= 100 us)'),
    (100.0, 100.0, False, 'ok'),
])
def test_verdict_words(bench, figure, target, at_most, words):
    scale = 1e6 if at_most else 1.0
    met, got = bench.verdict('x', figure, target, 'us', at_most=at_most, scale=scale)
    assert got == words and met is (words == 'ok')
