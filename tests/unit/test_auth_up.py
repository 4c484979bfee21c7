"""``./run up``'s key set: created when absent, never replaced, and the operator is told."""

from __future__ import annotations

import os

import pytest

from inv_auth.keys import ENV_KEYS_DIR, KeyFileError, load_trusted_keys
from inv_bringup.key_setup import prepare_keys


@pytest.fixture(autouse=True)
def _keep_env():
    saved = os.environ.get(ENV_KEYS_DIR)
    yield
    if saved is None:
        os.environ.pop(ENV_KEYS_DIR, None)
    else:
        os.environ[ENV_KEYS_DIR] = saved


def test_absent_key_set_is_created_and_pointed_at(tmp_path):
    d = tmp_path / 'keys'
    line = prepare_keys(str(d))
    assert (d / 'operator.key').exists() and (d / 'admission.pub').exists()
    assert (d / 'operator.key').stat().st_mode & 0o077 == 0
    assert os.environ[ENV_KEYS_DIR] == str(d)
    assert 'created a new key set' in line and str(d / 'operator.key') in line
    assert sorted(n for n, _ in load_trusted_keys(d / 'trusted').values()) == \
        ['dispatcher', 'operator']
    # a second start uses it as it is
    before = (d / 'admission.key').read_bytes()
    assert 'created a new key set' not in prepare_keys(str(d))
    assert (d / 'admission.key').read_bytes() == before


def test_no_init_and_partial_key_sets_are_one_line_errors(tmp_path):
    with pytest.raises(KeyFileError, match=r'\./run keys init') as exc:
        prepare_keys(str(tmp_path / 'none'), create=False)
    assert '\n' not in str(exc.value) and not (tmp_path / 'none').exists()
    d = tmp_path / 'partial'
    prepare_keys(str(d))
    (d / 'admission.pub').unlink()
    with pytest.raises(KeyFileError, match='admission public key'):
        prepare_keys(str(d))
    assert not (d / 'admission.pub').exists()          # never silently replaced


def test_fleet_up_creates_or_checks_the_dispatcher_keys(tmp_path, capsys):
    """``./run up --fleet`` prepares keys like ``./run up`` and stops with one line when the
    dispatcher cannot sign or the admissions would authorize no dispatcher."""
    import shutil
    from pathlib import Path

    from inv_auth.keys import init_keys
    from inv_bringup.up_cli import main as up_main
    fleet = Path(__file__).resolve().parents[2] / 'ros_ws/src/inv_bringup/scenarios/fleet3.yaml'
    d = tmp_path / 'k'
    assert up_main(['--fleet', str(fleet), '--keys', str(d), '--no-keys-init']) == 2
    assert 'keys init' in capsys.readouterr().err and not d.exists()
    init_keys(d)
    shutil.rmtree(d / 'dispatchers')              # a key set from before reservations were signed
    assert up_main(['--fleet', str(fleet), '--keys', str(d)]) == 2
    err = capsys.readouterr().err
    assert err.count('\n') == 1 and 'add-dispatcher' in err and 'dispatchers' in err
    init_keys(d, force=True)
    (d / 'dispatcher.key').unlink()
    assert up_main(['--fleet', str(fleet), '--keys', str(d)]) == 2
    assert 'dispatcher key' in capsys.readouterr().err
