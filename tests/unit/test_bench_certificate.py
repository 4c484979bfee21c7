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
    monkeypatch.setattr(mod, 'request_path', lambda params, dom, gain=None: (1e-5, 5e-5, 0, 391))
    monkeypatch.setattr(mod, 'request_breakdown',
                        lambda params, dom, gain=None: (1e-5, 5e-6, 5e-5, 1e-4, 1e-6))
    monkeypatch.setattr(mod, 'grid_mask', lambda params, dom, gain=None: (5e-4, 4e-3, 3, 9797))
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
    assert ('10.0 us CPU; be58b58 code in this run 50.0 us; ratio 0.20 (target <= 20 us) ok'
            in text), text
    assert 'differing from be58b58: 3 of 9797' in text, text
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


def test_the_request_path_figures_run_against_the_frozen_copy():
    spec = importlib.util.spec_from_file_location('bench_certificate_real',
                                                  ROOT / 'bench' / 'bench_certificate.py')
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    dom = mod.paper_domain()
    mod.REQUEST_POINTS = 20
    mod.GRID_SHAPE = (11, 9)
    now, old, n_diff, n = mod.request_path(mod.PlantParams(), dom)
    assert n == 20 and now > 0.0 and old > 0.0, (now, old, n)
    assert n_diff <= 2, f'{n_diff} of {n} decisions differ from the be58b58 code'
    now, old, g_diff, g_n = mod.grid_mask(mod.PlantParams(), dom)
    assert g_n == 99 and now > 0.0 and old > 0.0, (now, old, g_n)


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
