"""The dispatcher's credentials (ROS-free): its signing key and the check of the
operators' signed fleet requests, from the node's key path parameters
(docs/security.md §4b). ``v``: the dispatcher node's parameter values (name -> value).
"""

from __future__ import annotations

from pathlib import Path

from inv_auth.keys import KeyPaths, key_id, load_private_key, load_trusted_keys
from inv_auth.node_auth import state_file
from inv_auth.noncestore import NonceStore
from inv_auth.signed import FleetRequestFields
from inv_auth.verifiers import NonceVerifier

__all__ = ['dispatcher_key', 'fleet_verifier']


def dispatcher_key(v):
    """The dispatcher's private key from the path parameters, None if there is no file.

    Raises ValueError (KeyFileError) with one line for a file that exists but is not a
    usable private key (group/world readable, not Ed25519).
    """
    paths = KeyPaths.resolve(v['keys_dir'] or None)
    f = Path(v['dispatcher_key_file']).expanduser() if v['dispatcher_key_file'] else \
        paths.keys_dir / 'dispatcher.key'
    if not f.exists():
        return None
    return load_private_key(f, what='dispatcher key')


def fleet_verifier(v, own_key, namespace):
    """The check of operator-signed fleet requests (docs/security.md §4b): trusted operators
    from ``trusted_keys_dir`` (none if it does not exist: then only unsigned dry runs pass),
    never the dispatcher's own key; nonces in ``KEYS_DIR/state/fleet.nonces`` when the key
    directory exists (else in memory)."""
    paths = KeyPaths.resolve(v['keys_dir'] or None, trusted_dir=v['trusted_keys_dir'] or None)
    trusted = load_trusted_keys(paths.trusted_dir) if paths.trusted_dir.is_dir() else {}
    if own_key is not None:
        trusted.pop(key_id(own_key), None)
    path = v['nonce_store_file'] or (state_file(paths.keys_dir, namespace, 'nonces')
                                     if paths.keys_dir.is_dir() else None)
    if path is not None and not v['nonce_store_file']:
        Path(path).parent.mkdir(mode=0o700, exist_ok=True)     # DIR/state, owner only
    return NonceVerifier(FleetRequestFields, trusted, float(v['request_window']),
                         NonceStore(path), max_future_s=float(v['max_clock_skew']),
                         namespace=namespace)
