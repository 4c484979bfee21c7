"""./run reproduce --quick: every figure and the timing table are produced and non-trivial."""

import json

from inv_analysis import reproduce

FIGURES = ('fig1_input_constraint.png', 'fig4_s_vs_k11.png', 'fig_pareto.png',
           'fig5_regions.png', 'fig6_step_response.png', 'fig7_control_limits.png')


def test_reproduce_quick(tmp_path, capsys):
    assert reproduce.main(['--quick', '--out', str(tmp_path), '--seed', '0']) == 0
    for name in FIGURES:
        f = tmp_path / name
        assert f.is_file(), name
        assert f.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n', name
        assert f.stat().st_size > 15_000, name          # a drawn figure, not an empty canvas
    table = (tmp_path / 'timing.md').read_text()
    assert '| 26 |' in table and '2.171e+04' in table
    assert 'mode sampled' in table and 'MPC' in table
    assert table.count('\n|') >= 8
    assert 'Achievable-set computation time' in capsys.readouterr().out
    res = json.loads((tmp_path / 'results.json').read_text())
    assert abs(res['S']['K=0']['sampled']['S'] - res['S']['K=0']['steady']['S']) < 1e-12
    assert res['paper_gain_as_printed_certificate'].startswith('CertificateError')
    assert not res['cases']['[900.0, 100.0] K=0']['admitted']
    assert not res['cases']['[1200.0, 300.0] K=0']['admitted']
    assert res['rejected_simulation']['steps_outside'] > 0
