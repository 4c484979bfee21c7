"""Key files: creation, permissions, one-line errors, trust list, the ``keys`` command."""

from __future__ import annotations

import hashlib
import os
import stat
import subprocess
import sys

import pytest
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import ec, ed25519, rsa, x25519

from inv_auth.keys import (KeyFileError, KeyPaths, add_trusted, default_keys_dir,
                           ephemeral_keyset, init_keys, key_id, load_private_key,
                           load_public_key, load_trusted_keys, write_key_pair)
from inv_auth.keys_cli import main as keys_main


def _mode(p) -> int:
    return stat.S_IMODE(os.stat(p).st_mode)


def test_init_creates_owner_only_key_set(tmp_path):
    d = tmp_path / 'k'
    ids = init_keys(d)
    assert set(ids) == {'operator', 'dispatcher', 'admission'}
    assert _mode(d) == 0o700 and _mode(d / 'trusted') == 0o700
    for name, kid in ids.items():
        assert _mode(d / f'{name}.key') == 0o600
        priv = load_private_key(d / f'{name}.key')
        pub = load_public_key(d / f'{name}.pub')
        raw = pub.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
        assert kid == key_id(priv) == hashlib.sha256(raw).hexdigest()[:32]
        assert priv.public_key().public_bytes(serialization.Encoding.Raw,
                                              serialization.PublicFormat.Raw) == raw
    trusted = load_trusted_keys(d / 'trusted')
    assert {n for n, _ in trusted.values()} == {'operator', 'dispatcher'}     # not the admission
    assert set(trusted) == {ids['operator'], ids['dispatcher']}


def test_init_under_a_permissive_umask_still_owner_only(tmp_path):
    old = os.umask(0)
    try:
        init_keys(tmp_path / 'k')
    finally:
        os.umask(old)
    assert _mode(tmp_path / 'k' / 'operator.key') == 0o600


def test_init_refuses_to_overwrite_without_force(tmp_path):
    d = tmp_path / 'k'
    ids = init_keys(d)
    with pytest.raises(KeyFileError, match='exists; refusing to overwrite'):
        init_keys(d)
    assert key_id(load_private_key(d / 'operator.key')) == ids['operator']   # untouched
    ids2 = init_keys(d, force=True)
    assert ids2['operator'] != ids['operator']


@pytest.mark.parametrize('mode', [0o640, 0o604, 0o644, 0o660, 0o700])
def test_private_key_open_to_others_is_refused(tmp_path, mode):
    priv, _ = write_key_pair(tmp_path, 'op')
    os.chmod(priv, mode)
    if mode & 0o077:
        with pytest.raises(KeyFileError, match=f'chmod 600 {priv}'):
            load_private_key(priv)
    else:
        load_private_key(priv)


def _pem_private(key) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _pem_public(key) -> bytes:
    return key.public_key().public_bytes(serialization.Encoding.PEM,
                                         serialization.PublicFormat.SubjectPublicKeyInfo)


@pytest.mark.parametrize('content, match', [
    (None, 'does not exist'),
    (b'', 'not a PEM private key'),
    (b'hello world\n', 'not a PEM private key'),
    ('ec', r'is an elliptic-curve \(ECDSA\) key, not Ed25519'),
    ('x25519', 'is an X25519 key, not Ed25519'),
    ('public', 'holds a public key, not a private key'),
    ('encrypted', 'encrypted with a password'),
])
def test_private_key_errors_are_one_line(tmp_path, content, match):
    p = tmp_path / 'bad.key'
    if content == 'ec':
        content = _pem_private(ec.generate_private_key(ec.SECP256R1()))
    elif content == 'x25519':
        content = _pem_private(x25519.X25519PrivateKey.generate())
    elif content == 'public':
        content = _pem_public(ed25519.Ed25519PrivateKey.generate())
    elif content == 'encrypted':
        content = ed25519.Ed25519PrivateKey.generate().private_bytes(
            serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
            serialization.BestAvailableEncryption(b'pw'))
    if content is not None:
        fd = os.open(p, os.O_WRONLY | os.O_CREAT, 0o600)
        os.write(fd, content)
        os.close(fd)
    with pytest.raises(KeyFileError, match=match) as ei:
        load_private_key(p)
    assert '\n' not in str(ei.value) and str(p) in str(ei.value)


@pytest.mark.parametrize('beside', [False, True])
def test_a_public_key_given_as_the_private_key_says_so_not_chmod(tmp_path, beside):
    """``--key operator.pub`` (mode 0644, as every .pub) names the mistake, not a chmod."""
    priv, pub = write_key_pair(tmp_path, 'operator')
    if not beside:
        priv.unlink()
    with pytest.raises(KeyFileError) as ei:
        load_private_key(pub, what='operator key')
    msg = str(ei.value)
    assert 'holds a public key, not a private key' in msg and 'chmod' not in msg, msg
    assert (f'pass the private key {priv}' in msg) is beside, msg


@pytest.mark.parametrize('content, match', [
    (None, 'does not exist'),
    (b'garbage', 'not a PEM public key'),
    ('rsa', 'is an RSA key, not Ed25519'),
    ('private', 'holds a private key'),
])
def test_public_key_errors_are_one_line(tmp_path, content, match):
    p = tmp_path / 'bad.pub'
    if content == 'rsa':
        content = _pem_public(rsa.generate_private_key(public_exponent=65537, key_size=2048))
    elif content == 'private':
        content = _pem_private(ed25519.Ed25519PrivateKey.generate())
    if content is not None:
        p.write_bytes(content)
    with pytest.raises(KeyFileError, match=match) as ei:
        load_public_key(p)
    assert '\n' not in str(ei.value)


def test_a_directory_is_not_a_key(tmp_path):
    with pytest.raises(KeyFileError, match='is a directory'):
        load_public_key(tmp_path)


def test_add_trusted_and_its_refusals(tmp_path):
    d = tmp_path / 'k'
    init_keys(d)
    priv, pub = write_key_pair(tmp_path / 'alice', 'alice')
    dest = add_trusted(d / 'trusted', 'alice', pub)
    assert dest == d / 'trusted' / 'alice.pub'
    assert key_id(load_private_key(priv)) in load_trusted_keys(d / 'trusted')
    with pytest.raises(KeyFileError, match='exists'):
        add_trusted(d / 'trusted', 'alice', pub)
    with pytest.raises(KeyFileError, match="already trusted as 'alice'"):
        add_trusted(d / 'trusted', 'alice2', pub)
    with pytest.raises(KeyFileError, match='holds a private key'):
        add_trusted(d / 'trusted', 'bob', priv)
    with pytest.raises(KeyFileError, match='not valid'):
        add_trusted(d / 'trusted', '../evil', pub)


def test_a_bad_file_in_the_trust_directory_is_an_error(tmp_path):
    d = tmp_path / 'k'
    init_keys(d)
    (d / 'trusted' / 'junk.pub').write_text('not a key')
    with pytest.raises(KeyFileError, match='junk.pub'):
        load_trusted_keys(d / 'trusted')
    with pytest.raises(KeyFileError, match='does not exist'):
        load_trusted_keys(tmp_path / 'nowhere')


def test_default_location_and_environment():
    assert default_keys_dir({'INV_KEYS_DIR': '/x/y'}) == type(default_keys_dir({}))('/x/y')
    assert str(default_keys_dir({'XDG_CONFIG_HOME': '/cfg'})) == '/cfg/inv-suite/keys'
    assert str(default_keys_dir({})).endswith('.config/inv-suite/keys')
    p = KeyPaths.resolve(env={'INV_KEYS_DIR': '/k', 'INV_ADMISSION_PUB': '/other/a.pub'})
    assert str(p.operator_key) == '/k/operator.key' and str(p.admission_pub) == '/other/a.pub'
    assert str(p.trusted_dir) == '/k/trusted'
    p = KeyPaths.resolve('/given', operator_key='/o.key', env={'INV_KEYS_DIR': '/k'})
    assert str(p.keys_dir) == '/given' and str(p.operator_key) == '/o.key'


def test_ephemeral_keyset_is_complete(tmp_path):
    ks = ephemeral_keyset(tmp_path)
    assert ks.env() == {'INV_KEYS_DIR': str(tmp_path)}
    assert key_id(ks.operator) in ks.trusted() and key_id(ks.dispatcher) in ks.trusted()
    assert key_id(ks.admission) not in ks.trusted()
    assert key_id(load_public_key(ks.paths.admission_pub)) == key_id(ks.admission)


# ------------------------------------------------------------------ the command

def test_cli_init_new_add_list(tmp_path, capsys):
    d = tmp_path / 'k'
    assert keys_main(['init', str(d)]) == 0
    assert 'INV_KEYS_DIR' in capsys.readouterr().out
    assert keys_main(['init', str(d)]) == 2
    err = capsys.readouterr().err
    assert err.startswith('error: ') and err.count('\n') == 1 and '--force' in err
    assert keys_main(['new', 'op2', '--dir', str(d), '--trust']) == 0
    assert _mode(d / 'op2.key') == 0o600
    assert keys_main(['new', 'carol', '--dir', str(tmp_path / 'c')]) == 0
    assert keys_main(['add-operator', 'carol', str(tmp_path / 'c' / 'carol.pub'),
                      '--dir', str(d)]) == 0
    names = {n for n, _ in load_trusted_keys(d / 'trusted').values()}
    assert names == {'operator', 'dispatcher', 'op2', 'carol'}
    capsys.readouterr()
    assert keys_main(['list', str(d)]) == 0
    out = capsys.readouterr().out
    assert out.count('key id') == 4 + 4 + 1      # keys, trusted requesters, dispatchers
    os.chmod(d / 'operator.key', 0o644)
    assert keys_main(['list', str(d)]) == 2
    assert 'chmod 600' in capsys.readouterr().out


def test_init_authorizes_only_the_dispatcher_for_reservations(tmp_path):
    d = tmp_path / 'k'
    ids = init_keys(d)
    disp = load_trusted_keys(d / 'dispatchers', what='authorized-dispatchers')
    assert {n: kid for kid, (n, _) in disp.items()} == {'dispatcher': ids['dispatcher']}
    assert _mode(d / 'dispatchers') == 0o700
    assert KeyPaths.resolve(d, env={}).dispatchers_dir == d / 'dispatchers'
    assert KeyPaths.resolve(d, env={'INV_DISPATCHERS_DIR': str(tmp_path / 'x')}) \
        .dispatchers_dir == tmp_path / 'x'


def test_cli_add_dispatcher(tmp_path, capsys):
    d = tmp_path / 'k'
    assert keys_main(['init', str(d)]) == 0
    assert keys_main(['new', 'disp2', '--dir', str(tmp_path / 'o')]) == 0
    assert keys_main(['add-dispatcher', 'disp2', str(tmp_path / 'o' / 'disp2.pub'),
                      '--dir', str(d)]) == 0
    names = {n for n, _ in load_trusted_keys(d / 'dispatchers').values()}
    assert names == {'dispatcher', 'disp2'}
    # not a requester: authorizing a dispatcher does not let it ask for setpoints
    assert 'disp2' not in {n for n, _ in load_trusted_keys(d / 'trusted').values()}
    capsys.readouterr()
    # a private key is refused (one line, exit 2)
    assert keys_main(['add-dispatcher', 'bad', str(tmp_path / 'o' / 'disp2.key'),
                      '--dir', str(d)]) == 2
    assert 'private key' in capsys.readouterr().err


def test_cli_errors_are_one_line_without_traceback(tmp_path):
    env = {**os.environ, 'INV_KEYS_DIR': str(tmp_path / 'k')}
    r = subprocess.run([sys.executable, '-m', 'inv_auth.keys_cli', 'add-operator', 'x',
                        str(tmp_path / 'missing.pub')], capture_output=True, text=True, env=env)
    assert r.returncode == 2
    assert r.stderr.startswith('error: ') and r.stderr.count('\n') == 1
    assert 'Traceback' not in r.stderr and 'missing.pub' in r.stderr
    r = subprocess.run([sys.executable, '-m', 'inv_auth.keys_cli', 'init'], capture_output=True,
                       text=True, env=env)
    assert r.returncode == 0 and (tmp_path / 'k' / 'admission.key').exists()
