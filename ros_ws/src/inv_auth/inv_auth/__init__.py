"""inv_auth: application-layer authorization of the suite (ROS-free).

Owns: the principals' Ed25519 keys (files, permissions, key ids, trust lists, the
``keys`` command); every signed message as one table (:mod:`inv_auth.signed`: field
name, wire kind, message attribute) from which its exact bytes, its signature and its
reading from and writing into a message come; the verifiers (:mod:`inv_auth.verifiers`:
requests, reservations and fleet requests by window and nonces that survive a restart,
setpoints by admission key, pairing, lateness and sequence); the nodes' authorization
state (:mod:`inv_auth.node_auth`) and the signature audit of recorded runs
(:mod:`inv_auth.signature_audit`).

May import: ``cryptography``, ``inv_core`` and the standard library only (no rclpy, no
message types, no other suite package): messages are read and written by attribute
name, as the tables say. Why application-layer: the Fast DDS in the PyPI wheels is
built without DDS Security (see docs/security.md).
"""

from inv_auth.signature_audit import AuditItem, SignatureAudit, verify_bag_signatures
from inv_auth.keys import (ENV_ADMISSION_KEY, ENV_ADMISSION_PUB, ENV_KEYS_DIR, ENV_OPERATOR_KEY,
                           ENV_TRUSTED_DIR, KeyFileError, KeyPaths, KeySet, default_keys_dir,
                           ephemeral_keyset, init_keys, key_id, load_private_key, load_public_key,
                           load_trusted_keys)
from inv_auth.node_auth import AdmissionAuth, ControllerAuth
from inv_auth.noncestore import NonceStore
from inv_auth.sequence import SequenceCounter
from inv_auth.signed import (FLEET_REQUEST, REQUEST, RESERVATION, SETPOINT, SETPOINT_MODEL,
                             SETPOINT_WINDOW,
                             Field,
                             FleetRequestFields, Layout, RequestFields, ReservationFields,
                             SetpointFields, Signed, read_fields, sign, sign_message,
                             signed_bytes, write_signature)
from inv_auth.verifiers import REFUSAL_CODES, NonceVerifier, Refusal, SetpointVerifier
from inv_auth.wire import EncodingError

__all__ = [
    'KeyFileError', 'KeyPaths', 'KeySet', 'default_keys_dir', 'ephemeral_keyset', 'init_keys',
    'key_id', 'load_private_key', 'load_public_key', 'load_trusted_keys',
    'ENV_KEYS_DIR', 'ENV_OPERATOR_KEY', 'ENV_ADMISSION_KEY', 'ENV_ADMISSION_PUB', 'ENV_TRUSTED_DIR',
    'EncodingError', 'Refusal', 'REFUSAL_CODES', 'NonceStore', 'SequenceCounter',
    'Field', 'Layout', 'REQUEST', 'SETPOINT', 'SETPOINT_MODEL', 'SETPOINT_WINDOW', 'RESERVATION', 'FLEET_REQUEST',
    'RequestFields', 'SetpointFields', 'ReservationFields', 'FleetRequestFields', 'Signed',
    'signed_bytes', 'sign', 'read_fields', 'write_signature', 'sign_message',
    'NonceVerifier', 'SetpointVerifier', 'AdmissionAuth', 'ControllerAuth',
    'AuditItem', 'SignatureAudit', 'verify_bag_signatures',
]
