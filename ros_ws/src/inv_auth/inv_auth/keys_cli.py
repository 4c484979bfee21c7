"""``./run keys``: create and trust the suite's Ed25519 keys.

Usage::

    ./run keys init [DIR] [--force]           operator, dispatcher and admission key pairs;
                                              trusts the operator and the dispatcher, and
                                              authorizes the dispatcher for reservations
    ./run keys new NAME [--dir DIR] [--trust] [--force]
                                              one more principal (e.g. a second operator)
    ./run keys add-operator NAME PUB [--dir DIR] [--force]
                                              trust the public key file PUB as NAME
    ./run keys add-dispatcher NAME PUB [--dir DIR] [--force]
                                              authorize PUB as a fleet dispatcher (signs
                                              the reservations of reserve_setpoint)
    ./run keys list [DIR]                     the key set, its key ids and any problem

DIR defaults to ``$INV_KEYS_DIR``, else ``~/.config/inv-suite/keys``
(``$XDG_CONFIG_HOME/inv-suite/keys``). Exit status 0 on success, 2 on any
error (one line on stderr, no traceback).
"""

from __future__ import annotations

import argparse
import os
import stat
import sys
from pathlib import Path

from inv_auth.keys import (DISPATCHERS_SUBDIR, ENV_KEYS_DIR, PRINCIPALS, KeyFileError, KeyPaths, add_trusted,
                           init_keys, key_id, load_private_key, load_public_key,
                           load_trusted_keys, write_key_pair)

__all__ = ['main']


def _dir(given) -> Path:
    return KeyPaths.resolve(given).keys_dir


def _cmd_init(a) -> int:
    d = _dir(a.dir)
    ids = init_keys(d, force=a.force)
    print(f'key set created in {d} (directory 0700, private keys 0600):')
    for name, kid in ids.items():
        role = 'trusted requester' if PRINCIPALS.get(name) else 'signs setpoints'
        print(f'  {name:<10} {d / (name + ".key")}  key id {kid}  ({role})')
    print(f'  trusted requesters: {d / "trusted"}')
    print(f'  authorized fleet dispatchers: {d / DISPATCHERS_SUBDIR}')
    if a.dir:
        print(f'point the suite at it: export {ENV_KEYS_DIR}={d}')
    return 0


def _cmd_new(a) -> int:
    d = _dir(a.dir)
    priv, pub = write_key_pair(d, a.name, force=a.force)
    kid = key_id(load_public_key(pub))
    print(f'{a.name}: {priv} (private, 0600), {pub}; key id {kid}')
    if a.trust:
        dest = add_trusted(KeyPaths.resolve(d).trusted_dir, a.name, pub, force=a.force)
        print(f'trusted as a requester: {dest}')
    return 0


def _cmd_add(a) -> int:
    trusted = KeyPaths.resolve(a.dir).trusted_dir
    dest = add_trusted(trusted, a.name, a.pub, force=a.force)
    print(f'trusted {a.name!r} (key id {key_id(load_public_key(dest))}): {dest}')
    return 0


def _cmd_add_dispatcher(a) -> int:
    d = KeyPaths.resolve(a.dir).dispatchers_dir
    dest = add_trusted(d, a.name, a.pub, force=a.force)
    print(f'authorized {a.name!r} as a fleet dispatcher (key id '
          f'{key_id(load_public_key(dest))}): {dest}; restart the admissions to take it up')
    return 0


def _cmd_list(a) -> int:
    paths = KeyPaths.resolve(a.dir)
    d = paths.keys_dir
    if not d.is_dir():
        raise KeyFileError(f'no key set at {d} (create one with: ./run keys init)')
    mode = stat.S_IMODE(os.stat(d).st_mode)
    print(f'key set {d} (mode {mode:04o}{"" if not mode & 0o077 else ", WARNING: open to others"})')
    problems = 0
    for f in sorted(d.glob('*.key')):
        try:
            print(f'  {f.stem:<10} key id {key_id(load_private_key(f))}  {f}')
        except KeyFileError as exc:
            problems += 1
            print(f'  {f.stem:<10} PROBLEM: {exc}')
    try:
        trusted = load_trusted_keys(paths.trusted_dir)
    except KeyFileError as exc:
        problems += 1
        print(f'  trusted requesters: PROBLEM: {exc}')
    else:
        print(f'  trusted requesters ({paths.trusted_dir}):')
        for kid, (name, _) in trusted.items():
            print(f'    {name:<10} key id {kid}')
    if paths.dispatchers_dir.is_dir():
        try:
            disp = load_trusted_keys(paths.dispatchers_dir, what='authorized-dispatchers')
        except KeyFileError as exc:
            problems += 1
            print(f'  authorized fleet dispatchers: PROBLEM: {exc}')
        else:
            print(f'  authorized fleet dispatchers ({paths.dispatchers_dir}):')
            for kid, (name, _) in disp.items():
                print(f'    {name:<10} key id {kid}')
    else:
        print(f'  authorized fleet dispatchers: none ({paths.dispatchers_dir} does not exist)')
    return 0 if not problems else 2


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog='./run keys', description=__doc__.splitlines()[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog='\n'.join(__doc__.splitlines()[2:]))
    sub = ap.add_subparsers(dest='cmd', required=True)
    p = sub.add_parser('init', help='create operator, dispatcher and admission key pairs')
    p.add_argument('dir', nargs='?', help='key directory (default: $INV_KEYS_DIR or '
                   '~/.config/inv-suite/keys)')
    p.add_argument('--force', action='store_true', help='overwrite an existing key set')
    p.set_defaults(fn=_cmd_init)
    p = sub.add_parser('new', help='create one more principal key pair')
    p.add_argument('name')
    p.add_argument('--dir', help='key directory')
    p.add_argument('--trust', action='store_true', help='also trust it as a requester')
    p.add_argument('--force', action='store_true', help='overwrite existing files')
    p.set_defaults(fn=_cmd_new)
    p = sub.add_parser('add-operator', help='trust a requester public key (PEM)')
    p.add_argument('name')
    p.add_argument('pub', help='the Ed25519 public key file (.pub)')
    p.add_argument('--dir', help='key directory (its trusted/ is written; or $INV_TRUSTED_DIR)')
    p.add_argument('--force', action='store_true', help='replace a key already trusted as NAME')
    p.set_defaults(fn=_cmd_add)
    p = sub.add_parser('add-dispatcher', help='authorize a fleet dispatcher public key (PEM)')
    p.add_argument('name')
    p.add_argument('pub', help='the Ed25519 public key file (.pub)')
    p.add_argument('--dir', help='key directory (its dispatchers/ is written; or '
                   '$INV_DISPATCHERS_DIR)')
    p.add_argument('--force', action='store_true', help='replace a key already authorized as NAME')
    p.set_defaults(fn=_cmd_add_dispatcher)
    p = sub.add_parser('list', help='show the key set and any problem')
    p.add_argument('dir', nargs='?')
    p.set_defaults(fn=_cmd_list)
    return ap


def main(argv=None) -> int:
    a = _parser().parse_args(argv)
    try:
        return a.fn(a)
    except KeyFileError as exc:
        print(f'error: {exc}', file=sys.stderr)
        return 2
    except OSError as exc:
        print(f'error: {exc.filename or ""}: {exc.strerror}', file=sys.stderr)
        return 2


if __name__ == '__main__':
    sys.exit(main())
