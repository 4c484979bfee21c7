"""Ed25519 keys of the suite's principals: files, permissions, key ids, trust lists.

Principals (each an Ed25519 key pair, PEM files):

* ``operator``: signs setpoint requests (``./run admit``);
* ``dispatcher``: the fleet dispatcher, signs the requests it sends each inverter;
* ``admission``: the admission node, signs every setpoint (and plan) it publishes;
  the controller is configured with its public key.

Key directory layout (``keys init``; default :func:`default_keys_dir`)::

    DIR/                      mode 0700
      operator.key            PKCS#8 PEM private key, mode 0600
      operator.pub            SubjectPublicKeyInfo PEM public key, mode 0644
      dispatcher.key / .pub
      admission.key / .pub
      trusted/                mode 0700: public keys the admission node accepts requests from
        operator.pub          one file per principal, NAME.pub; NAME is the principal's name
        dispatcher.pub
      dispatchers/            mode 0700: dispatchers an admission accepts fleet reservations
        dispatcher.pub        (PREPARE/COMMIT/ABORT of reserve_setpoint) from

A private key file must be readable by its owner only: a group- or
world-accessible one is refused (as ssh does), with the ``chmod`` that fixes it.
Public keys and private keys never travel as ROS parameters (anyone on the DDS
domain can read parameters): nodes get *paths*, through the environment
(:data:`ENV_KEYS_DIR` ...) or path parameters.

The key id of a public key is the first 16 bytes of SHA-256 over its raw 32
bytes, as 32 lower-case hex digits (:func:`key_id`).
"""

from __future__ import annotations

import hashlib
import os
import re
import stat
from dataclasses import dataclass
from pathlib import Path

from cryptography.exceptions import UnsupportedAlgorithm
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import ed25519

__all__ = ['KeyFileError', 'ENV_KEYS_DIR', 'ENV_OPERATOR_KEY', 'ENV_ADMISSION_KEY',
           'ENV_ADMISSION_PUB', 'ENV_TRUSTED_DIR', 'ENV_DISPATCHERS_DIR', 'PRINCIPALS',
           'TRUSTED_SUBDIR', 'DISPATCHERS_SUBDIR', 'DISPATCHER_PRINCIPALS',
           'default_keys_dir', 'KeyPaths', 'key_id', 'public_raw', 'generate_key',
           'write_key_pair', 'load_private_key', 'load_public_key', 'load_trusted_keys',
           'add_trusted', 'init_keys', 'KeySet', 'ephemeral_keyset', 'check_name']

#: Directory of the key set (overrides the default location).
ENV_KEYS_DIR = 'INV_KEYS_DIR'
#: Private key the operator CLI signs with (default ``$INV_KEYS_DIR/operator.key``).
ENV_OPERATOR_KEY = 'INV_OPERATOR_KEY'
#: Private key the admission node signs setpoints with (default ``DIR/admission.key``).
ENV_ADMISSION_KEY = 'INV_ADMISSION_KEY'
#: Admission public key the controller accepts setpoints from (default ``DIR/admission.pub``).
ENV_ADMISSION_PUB = 'INV_ADMISSION_PUB'
#: Directory of trusted requester public keys (default ``DIR/trusted``).
ENV_TRUSTED_DIR = 'INV_TRUSTED_DIR'
#: Directory of authorized dispatcher public keys (default ``DIR/dispatchers``).
ENV_DISPATCHERS_DIR = 'INV_DISPATCHERS_DIR'

#: Principals ``keys init`` creates, and whether the admission trusts them as requesters.
PRINCIPALS = {'operator': True, 'dispatcher': True, 'admission': False}
TRUSTED_SUBDIR = 'trusted'
#: Principals ``keys init`` authorizes as fleet dispatchers (signers of reservations).
DISPATCHER_PRINCIPALS = ('dispatcher',)
DISPATCHERS_SUBDIR = 'dispatchers'

_NAME = re.compile(r'^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$')


class KeyFileError(ValueError):
    """A key file is missing, unreadable, too permissive, not a key or not Ed25519.

    The message is one line and names the file.
    """


def check_name(name: str) -> str:
    """``name`` if it is a valid principal name (letters, digits, ``_.-``, <= 64), else raise."""
    if not isinstance(name, str) or not _NAME.match(name) or name.endswith(('.key', '.pub')):
        raise KeyFileError(f'principal name {name!r} is not valid: use 1-64 letters, digits, '
                           "'_', '.', '-', starting with a letter or digit")
    return name


def default_keys_dir(env=None) -> Path:
    """``$INV_KEYS_DIR``, else ``$XDG_CONFIG_HOME/inv-suite/keys``, else ``~/.config/inv-suite/keys``."""
    env = os.environ if env is None else env
    if env.get(ENV_KEYS_DIR):
        return Path(env[ENV_KEYS_DIR]).expanduser()
    base = env.get('XDG_CONFIG_HOME') or os.path.join(os.path.expanduser('~'), '.config')
    return Path(base) / 'inv-suite' / 'keys'


@dataclass(frozen=True)
class KeyPaths:
    """Where each node and the CLI find their keys (paths only, never key material).

    Resolve with :meth:`resolve`: an explicit argument wins, then the specific
    environment variable, then the file in the key directory.
    """

    keys_dir: Path
    operator_key: Path
    admission_key: Path
    admission_pub: Path
    trusted_dir: Path
    dispatchers_dir: Path | None = None

    @classmethod
    def resolve(cls, keys_dir=None, *, operator_key=None, admission_key=None,
                admission_pub=None, trusted_dir=None, dispatchers_dir=None,
                env=None) -> 'KeyPaths':
        env = os.environ if env is None else env
        d = Path(keys_dir).expanduser() if keys_dir else default_keys_dir(env)

        def pick(given, var, default):
            if given:
                return Path(given).expanduser()
            if env.get(var):
                return Path(env[var]).expanduser()
            return default
        return cls(keys_dir=d,
                   operator_key=pick(operator_key, ENV_OPERATOR_KEY, d / 'operator.key'),
                   admission_key=pick(admission_key, ENV_ADMISSION_KEY, d / 'admission.key'),
                   admission_pub=pick(admission_pub, ENV_ADMISSION_PUB, d / 'admission.pub'),
                   trusted_dir=pick(trusted_dir, ENV_TRUSTED_DIR, d / TRUSTED_SUBDIR),
                   dispatchers_dir=pick(dispatchers_dir, ENV_DISPATCHERS_DIR,
                                        d / DISPATCHERS_SUBDIR))


def public_raw(key) -> bytes:
    """The 32 raw bytes of an Ed25519 public key (or of a private key's public half)."""
    if isinstance(key, ed25519.Ed25519PrivateKey):
        key = key.public_key()
    if not isinstance(key, ed25519.Ed25519PublicKey):
        raise TypeError(f'expected an Ed25519 key, got {type(key).__name__}')
    return key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)


def key_id(key) -> str:
    """Key id: hex of the first 16 bytes of SHA-256 over the raw public key (32 hex digits)."""
    return hashlib.sha256(public_raw(key)).digest()[:16].hex()


def generate_key() -> ed25519.Ed25519PrivateKey:
    """A fresh Ed25519 private key (from the OS's CSPRNG, through OpenSSL)."""
    return ed25519.Ed25519PrivateKey.generate()


def _private_pem(key: ed25519.Ed25519PrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _public_pem(key) -> bytes:
    if isinstance(key, ed25519.Ed25519PrivateKey):
        key = key.public_key()
    return key.public_bytes(serialization.Encoding.PEM,
                            serialization.PublicFormat.SubjectPublicKeyInfo)


def _write_file(path: Path, data: bytes, mode: int, force: bool) -> None:
    """Write ``data`` with ``mode`` from creation on (never briefly more permissive)."""
    if path.exists() and not force:
        raise KeyFileError(f'{path} exists; refusing to overwrite it (use --force)')
    tmp = path.with_name(f'.{path.name}.tmp{os.getpid()}')
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_EXCL, mode)
    try:
        os.fchmod(fd, mode)                          # umask may have narrowed it
        os.write(fd, data)
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)


def _ensure_dir(path: Path) -> None:
    path.mkdir(mode=0o700, parents=True, exist_ok=True)
    os.chmod(path, 0o700)


def write_key_pair(directory, name: str, *, force: bool = False,
                   key: ed25519.Ed25519PrivateKey | None = None) -> tuple[Path, Path]:
    """Create ``DIR/NAME.key`` (0600) and ``DIR/NAME.pub`` (0644); returns both paths.

    Raises
    ------
    KeyFileError
        If either file exists and ``force`` is false, or ``name`` is not valid.
    """
    check_name(name)
    d = Path(directory).expanduser()
    _ensure_dir(d)
    priv, pub = d / f'{name}.key', d / f'{name}.pub'
    if not force:
        for p in (priv, pub):
            if p.exists():
                raise KeyFileError(f'{p} exists; refusing to overwrite it (use --force)')
    key = generate_key() if key is None else key
    _write_file(priv, _private_pem(key), 0o600, force)
    _write_file(pub, _public_pem(key), 0o644, force)
    return priv, pub


def _read(path, what: str) -> bytes:
    p = Path(path).expanduser()
    try:
        return p.read_bytes()
    except FileNotFoundError:
        raise KeyFileError(f'{what} {p} does not exist (create keys with: ./run keys init)') \
            from None
    except IsADirectoryError:
        raise KeyFileError(f'{what} {p} is a directory, not a key file') from None
    except OSError as exc:
        raise KeyFileError(f'{what} {p} cannot be read: {exc.strerror}') from None


def load_private_key(path, *, what: str = 'private key') -> ed25519.Ed25519PrivateKey:
    """Load an Ed25519 private key from a PEM file readable by its owner only.

    Raises
    ------
    KeyFileError
        Missing or unreadable file, group/world permissions (the message gives the
        ``chmod``), not a PEM private key (e.g. a public key), not Ed25519.
    """
    p = Path(path).expanduser()
    data = _read(p, what)
    if b'PUBLIC KEY' in data and b'PRIVATE KEY' not in data:
        # before the mode check: a .pub is world-readable by design, chmod is not the fix
        beside = p.with_suffix('.key')
        fix = (f'pass the private key {beside}' if p.suffix == '.pub' and beside.is_file()
               else 'pass the private key file (NAME.key, mode 600), not NAME.pub')
        raise KeyFileError(f'{what} {p} holds a public key, not a private key: {fix}')
    mode = stat.S_IMODE(os.stat(p).st_mode)
    if mode & 0o077:
        raise KeyFileError(f'{what} {p} is accessible by group or others (mode {mode:04o}); '
                           f'refusing to use it: run chmod 600 {p}')
    try:
        key = serialization.load_pem_private_key(data, password=None)
    except TypeError:
        raise KeyFileError(f'{what} {p} is encrypted with a password (not supported: '
                           'protect it with file permissions)') from None
    except (ValueError, UnsupportedAlgorithm):
        raise KeyFileError(f'{what} {p} is not a PEM private key') from None
    if not isinstance(key, ed25519.Ed25519PrivateKey):
        raise KeyFileError(f'{what} {p} is an {_kind(key)} key, not Ed25519')
    return key


def load_public_key(path, *, what: str = 'public key') -> ed25519.Ed25519PublicKey:
    """Load an Ed25519 public key from a PEM file (SubjectPublicKeyInfo).

    Raises
    ------
    KeyFileError
        Missing or unreadable file, a private key given where a public key is
        expected, not a PEM public key, not Ed25519.
    """
    p = Path(path).expanduser()
    data = _read(p, what)
    if b'PRIVATE KEY' in data:
        raise KeyFileError(f'{what} {p} holds a private key: give the .pub file (and keep the '
                           'private key where it is)')
    try:
        key = serialization.load_pem_public_key(data)
    except (ValueError, UnsupportedAlgorithm):
        raise KeyFileError(f'{what} {p} is not a PEM public key') from None
    if not isinstance(key, ed25519.Ed25519PublicKey):
        raise KeyFileError(f'{what} {p} is an {_kind(key)} key, not Ed25519')
    return key


def _kind(key) -> str:
    from cryptography.hazmat.primitives.asymmetric import dsa, ec, ed448, rsa, x448, x25519
    for kind, classes in (('RSA', (rsa.RSAPrivateKey, rsa.RSAPublicKey)),
                          ('elliptic-curve (ECDSA)', (ec.EllipticCurvePrivateKey,
                                                      ec.EllipticCurvePublicKey)),
                          ('DSA', (dsa.DSAPrivateKey, dsa.DSAPublicKey)),
                          ('X25519', (x25519.X25519PrivateKey, x25519.X25519PublicKey)),
                          ('Ed448', (ed448.Ed448PrivateKey, ed448.Ed448PublicKey)),
                          ('X448', (x448.X448PrivateKey, x448.X448PublicKey))):
        if isinstance(key, classes):
            return kind
    return type(key).__name__


def load_trusted_keys(directory, *, what: str = 'trusted-keys') -> dict:
    """``{key_id: (name, public_key)}`` from every ``NAME.pub`` in ``directory``.

    Raises
    ------
    KeyFileError
        If the directory does not exist, or any ``.pub`` file in it is not an
        Ed25519 public key (a bad trust file is an error, not silently skipped).
    """
    d = Path(directory).expanduser()
    if not d.is_dir():
        fix = ('./run keys init, or ./run keys add-dispatcher NAME PUB' if what != 'trusted-keys'
               else './run keys init, or ./run keys add-operator NAME PUB')
        raise KeyFileError(f'{what} directory {d} does not exist (create it with: {fix})')
    out = {}
    for f in sorted(d.glob('*.pub')):
        pub = load_public_key(f, what='trusted key')
        kid = key_id(pub)
        out[kid] = (f.stem, pub)
    return out


def add_trusted(directory, name: str, pub_path, *, force: bool = False) -> Path:
    """Copy the Ed25519 public key ``pub_path`` into the trust directory as ``NAME.pub``.

    Returns the written path. Refuses a private key, a non-Ed25519 key, an
    existing name (without ``force``) and a key already trusted under another name.
    """
    check_name(name)
    pub = load_public_key(pub_path)
    d = Path(directory).expanduser()
    _ensure_dir(d)
    kid = key_id(pub)
    for f in sorted(d.glob('*.pub')):
        if f.stem == name:
            continue
        try:
            other = load_public_key(f, what='trusted key')
        except KeyFileError:
            continue
        if key_id(other) == kid:
            raise KeyFileError(f'key {kid} is already trusted as {f.stem!r} ({f})')
    dest = d / f'{name}.pub'
    _write_file(dest, _public_pem(pub), 0o644, force)
    return dest


def init_keys(directory=None, *, force: bool = False, principals=None) -> dict:
    """Create the key set in ``directory`` (default :func:`default_keys_dir`).

    Creates a key pair per principal of :data:`PRINCIPALS` (or of ``principals``,
    a mapping name -> trusted as a requester), and trusts the requesters' public
    keys in ``DIR/trusted`` and the dispatcher's in ``DIR/dispatchers``. Refuses to overwrite any existing key file unless
    ``force``. Returns ``{name: key_id}``.
    """
    d = Path(directory).expanduser() if directory else default_keys_dir()
    principals = PRINCIPALS if principals is None else dict(principals)
    if not force:
        for name in principals:
            for suffix in ('.key', '.pub'):
                if (d / f'{name}{suffix}').exists():
                    raise KeyFileError(f'{d / (name + suffix)} exists; refusing to overwrite '
                                       'the key set (use --force)')
    _ensure_dir(d)
    trusted = d / TRUSTED_SUBDIR
    _ensure_dir(trusted)
    dispatchers = d / DISPATCHERS_SUBDIR
    _ensure_dir(dispatchers)
    ids = {}
    for name, requester in principals.items():
        _, pub = write_key_pair(d, name, force=True)
        key = load_public_key(pub)
        ids[name] = key_id(key)
        if requester:
            _write_file(trusted / f'{name}.pub', _public_pem(key), 0o644, True)
        if name in DISPATCHER_PRINCIPALS:
            _write_file(dispatchers / f'{name}.pub', _public_pem(key), 0o644, True)
    return ids


@dataclass(frozen=True)
class KeySet:
    """A complete key set in one directory (see :func:`ephemeral_keyset`)."""

    paths: KeyPaths
    operator: ed25519.Ed25519PrivateKey
    dispatcher: ed25519.Ed25519PrivateKey
    admission: ed25519.Ed25519PrivateKey

    def env(self) -> dict:
        """Environment variables that point nodes and the CLI at this key set."""
        return {ENV_KEYS_DIR: str(self.paths.keys_dir)}

    def trusted(self) -> dict:
        """``{key_id: (name, public_key)}`` of the trusted requesters."""
        return load_trusted_keys(self.paths.trusted_dir)

    def dispatchers(self) -> dict:
        """``{key_id: (name, public_key)}`` of the authorized fleet dispatchers."""
        return load_trusted_keys(self.paths.dispatchers_dir, what='authorized-dispatchers')


def ephemeral_keyset(directory) -> KeySet:
    """A throw-away key set for demos and tests, created in ``directory``.

    ``directory`` (e.g. a ``tempfile.mkdtemp()``) is used as the key directory:
    all three principals, the trust directory, owner-only permissions. Point
    processes at it with :meth:`KeySet.env`.
    """
    d = Path(directory)
    init_keys(d, force=True)
    paths = KeyPaths.resolve(d, env={})
    return KeySet(paths=paths,
                  operator=load_private_key(paths.operator_key),
                  dispatcher=load_private_key(d / 'dispatcher.key'),
                  admission=load_private_key(paths.admission_key))
