"""The key files the commands need: the suite's (``./run up``), the dispatcher's
(``./run up --fleet``) and the operator's (``./run admit``, ``./run admit --fleet``).

Each is one check with one line for the operator (a :class:`~inv_auth.keys.KeyFileError`
naming the missing file and the ``./run keys`` command that creates it); docs/security.md.
"""

from __future__ import annotations

import os

from inv_auth.keys import (ENV_KEYS_DIR, KeyFileError, KeyPaths, init_keys,
                           load_private_key)

__all__ = ['prepare_keys', 'check_dispatcher_keys', 'operator_key']


def prepare_keys(keys_dir=None, *, create: bool = True) -> str:
    """Point the nodes at the key set (``$INV_KEYS_DIR``); one line telling the operator.

    A key directory that does not exist yet is created with ``keys init`` (new
    operator, dispatcher and admission keys of this user, owner-only: nothing is
    trusted that this user did not just create); ``create=False`` stops instead.
    One that exists but lacks the admission key, its public key or the trust
    directory is an error naming the file (never silently replaced).

    Raises
    ------
    KeyFileError
        One line with the ``./run keys init`` command.
    """
    paths = KeyPaths.resolve(keys_dir)
    created = ''
    if not paths.keys_dir.exists():
        if not create:
            raise KeyFileError(f'no key set at {paths.keys_dir}: create one with ./run keys init '
                               f'{paths.keys_dir} (or set INV_KEYS_DIR, or pass --keys DIR)')
        init_keys(paths.keys_dir)
        created = 'created a new key set: '
    for f, what in ((paths.admission_key, 'admission signing key'),
                    (paths.admission_pub, 'admission public key'),
                    (paths.trusted_dir, 'trusted-keys directory')):
        if not f.exists():
            raise KeyFileError(f'no {what} at {f}: create the key set with ./run keys init '
                               f'{paths.keys_dir} (or set INV_KEYS_DIR, or pass --keys DIR)')
    os.environ[ENV_KEYS_DIR] = str(paths.keys_dir)
    trusted = sorted(p.stem for p in paths.trusted_dir.glob('*.pub'))
    return (f'keys: {created}{paths.keys_dir}; sign requests with {paths.operator_key} '
            f'(./run admit; another operator: ./run keys add-operator NAME PUB); the admission '
            f'trusts {paths.trusted_dir}/*.pub ({", ".join(trusted) or "none"}), the controller '
            f'applies setpoints signed by {paths.admission_pub}')


def check_dispatcher_keys(keys_dir=None):
    """The dispatcher's signing key of the key set (docs/security.md §4b): its path.

    Raises
    ------
    KeyFileError
        One line: the dispatcher key or the authorized-dispatchers directory is missing.
    """
    kp = KeyPaths.resolve(keys_dir)
    for f, what in ((kp.keys_dir / 'dispatcher.key', 'dispatcher key'),
                    (kp.dispatchers_dir, 'authorized-dispatchers directory')):
        if not f.exists():
            raise KeyFileError(f'no {what} at {f}: ./run keys add-dispatcher dispatcher '
                               f'{kp.keys_dir}/dispatcher.pub (or ./run keys init a new set)')
    return kp.keys_dir / 'dispatcher.key'


def operator_key(keys_dir, key_file, *, dry_run: bool):
    """The operator's private key (``key_file``, ``$INV_OPERATOR_KEY``, else
    ``keys_dir/operator.key``); None for an unsigned dry run without a key.

    Raises
    ------
    KeyFileError
        One line: which file is missing and how to create one.
    """
    paths = KeyPaths.resolve(keys_dir, operator_key=key_file)
    if not paths.operator_key.exists():
        if dry_run:
            return None                    # dry runs are open unless the node requires a key
        raise KeyFileError(f'no operator key at {paths.operator_key}: create one with '
                           './run keys init (or set INV_KEYS_DIR, or pass --keys DIR)')
    return load_private_key(paths.operator_key, what='operator key')
