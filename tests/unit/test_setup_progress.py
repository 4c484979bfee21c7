"""Set-up's progress line says what pip is doing after resolution (it used to repeat
"188 of about 188 packages resolved" for the whole download and install)."""

import importlib.util
from pathlib import Path

import pytest

_spec = importlib.util.spec_from_file_location(
    'setup_env', Path(__file__).resolve().parents[2] / 'tools' / 'setup_env.py')
setup_env = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(setup_env)

_RESOLVE = ['Collecting numpy==2.2.6 (from -r requirements.txt (line 90))\n',
            'Requirement already satisfied: pyyaml==6.0.2 in ./.venv/lib (6.0.2)\n',
            'Collecting scipy==1.15.3 (from -r requirements.txt (line 120))\n']


@pytest.mark.parametrize('n_req, extra, says, not_says', [
    (5, [], '3 of about 5 packages resolved', None),
    (3, [], 'all 3 packages resolved; downloading or preparing', 'of about'),
    (3, ['  Downloading numpy-2.2.6-cp311-cp311-manylinux.whl (16.8 MB)\n'],
     '1 downloaded (last numpy-2.2.6-cp311-cp311-manylinux.whl)', 'of about'),
    (3, ['  Downloading numpy-2.2.6.whl (16.8 MB)\n', 'Building wheels for collected packages: x\n',
      '  Building wheel for pycdr2 (pyproject.toml): started\n'],
     'building a wheel for pycdr2', 'of about'),
    (3, ['  Downloading numpy-2.2.6.whl (16.8 MB)\n',
      'Installing collected packages: numpy, scipy\n'], 'installing 2 package(s)', 'of about'),
])
def test_progress_line_names_the_phase(n_req, extra, says, not_says):
    ph = setup_env.PipPhase(n_req)
    for line in _RESOLVE + extra:
        ph.see(line)
    text = ph.busy()
    assert says in text, f'progress line {text!r} does not say {says!r}'
    if not_says:
        assert not_says not in text, f'progress line {text!r} still counts resolutions'
