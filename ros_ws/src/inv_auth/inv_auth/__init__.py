"""inv_auth: application-layer authorization of the suite (ROS-free).

Owns: the principals' Ed25519 keys (files, permissions, key ids, trust lists,
the ``keys`` command), the exact signed bytes of setpoint requests, of
setpoints, of the fleet's reservations and fleet requests, the admission's request verifier (window, nonces that survive a
restart), the controller's setpoint verifier (admission key, pairing,
lateness, sequence), and the signature audit of recorded runs.

May import: ``cryptography``, ``inv_core`` and the standard library only (no
rclpy, no message types, no other suite package): nodes convert their messages
to the plain field dataclasses here. Why application-layer: the Fast DDS in the
PyPI wheels is built without DDS Security (see docs/security.md).
"""

from inv_auth.audit import AuditItem, SignatureAudit, verify_bag_signatures
from inv_auth.keys import (ENV_ADMISSION_KEY, ENV_ADMISSION_PUB, ENV_KEYS_DIR, ENV_OPERATOR_KEY,
                           ENV_TRUSTED_DIR, KeyFileError, KeyPaths, KeySet, default_keys_dir,
                           ephemeral_keyset, init_keys, key_id, load_private_key, load_public_key,
                           load_trusted_keys)
from inv_auth.node_auth import AdmissionAuth, ControllerAuth, request_fields_from, sign_operator_request
from inv_auth.noncestore import NonceStore
from inv_auth.request_auth import (REFUSAL_CODES, Refusal, RequestFields, RequestVerifier,
                                   SignedRequest, request_bytes, sign_request)
from inv_auth.setpoint_auth import (SequenceCounter, SetpointFields, SetpointVerifier,
                                    SignedSetpoint, setpoint_bytes, sign_setpoint)
from inv_auth.fleet_auth import (FleetRequestFields, FleetRequestVerifier, ReservationFields,
                                 ReservationVerifier, fleet_request_bytes, reservation_bytes,
                                 sign_fleet_request, sign_reservation)
from inv_auth.wire import EncodingError

__all__ = [
    'KeyFileError', 'KeyPaths', 'KeySet', 'default_keys_dir', 'ephemeral_keyset', 'init_keys',
    'key_id', 'load_private_key', 'load_public_key', 'load_trusted_keys',
    'ENV_KEYS_DIR', 'ENV_OPERATOR_KEY', 'ENV_ADMISSION_KEY', 'ENV_ADMISSION_PUB', 'ENV_TRUSTED_DIR',
    'EncodingError', 'Refusal', 'REFUSAL_CODES', 'NonceStore',
    'RequestFields', 'SignedRequest', 'request_bytes', 'sign_request', 'RequestVerifier',
    'SetpointFields', 'SignedSetpoint', 'setpoint_bytes', 'sign_setpoint', 'SequenceCounter',
    'SetpointVerifier', 'AdmissionAuth', 'ControllerAuth', 'request_fields_from',
    'sign_operator_request', 'AuditItem', 'SignatureAudit', 'verify_bag_signatures',
    'ReservationFields', 'reservation_bytes', 'sign_reservation', 'ReservationVerifier',
    'FleetRequestFields', 'fleet_request_bytes', 'sign_fleet_request', 'FleetRequestVerifier',
]
