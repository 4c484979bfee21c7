"""The whole signed path as the nodes will hold it (ROS-free facades), with restarts:
operator CLI -> admission (verify, sign setpoint) -> controller (verify)."""

from __future__ import annotations

import array
import dataclasses
import time
from types import SimpleNamespace

import pytest

from inv_auth.keys import KeyFileError, KeyPaths, ephemeral_keyset, init_keys
from inv_auth.keys import load_private_key
from inv_auth.node_auth import AdmissionAuth, ControllerAuth, state_file
from inv_auth.signed import RequestFields, SetpointFields, read_fields, sign
from inv_auth.verifiers import BAD_SIGNATURE, REPLAYED, UNKNOWN_KEY, UNSIGNED, WRONG_NAMESPACE
from inv_core import PlantParams


def _msg_like(sr):
    """A RequestSetpoint request as rclpy hands it (uint8[] as array.array)."""
    f = sr.fields
    return SimpleNamespace(p_ref=f.p_ref, q_ref=f.q_ref, mode=f.mode, plan=f.plan,
                           dry_run=f.dry_run, target_namespace=f.namespace,
                           nonce=array.array('B', f.nonce), stamp_ns=f.stamp_ns,
                           key_id=sr.key_id, signature=array.array('B', sr.signature))


def _setpoint(req_fields, key_id, i=0):
    return SetpointFields.single(namespace='', pairing_token='', certificate_id=f'c{i}',
                                 admitted=True, run_id=7, start_step=100 + i,
                                 p_ref=req_fields.p_ref, q_ref=req_fields.q_ref,
                                 gain=(0.08, 0.06, -0.02, 0.16), ts=1e-3, params=PlantParams(),
                                 request_key_id=key_id, request_nonce=req_fields.nonce)


@pytest.fixture
def keyset(tmp_path):
    return ephemeral_keyset(tmp_path / 'keys')


def test_signed_request_to_applied_setpoint_and_restarts(keyset):
    paths = keyset.paths
    adm = AdmissionAuth(paths, namespace='/inverter', pairing_token='pair-1')
    ctl = ControllerAuth(paths, namespace='/inverter', pairing_token='pair-1')
    sr = sign(load_private_key(paths.operator_key, what='operator key'),
              RequestFields(3000.0, -600.0, 'sampled', namespace='/inverter'))
    req = _msg_like(sr)
    fields = read_fields(RequestFields, req)
    assert adm.check_request(fields, req.key_id, req.signature) is None
    assert adm.signer(req.key_id) == 'operator'
    ss = adm.sign_setpoint(_setpoint(fields, req.key_id))
    assert ss.fields.namespace == '/inverter' and ss.fields.pairing_token == 'pair-1'
    assert ctl.check_setpoint(ss.fields, ss.key_id, ss.signature) is None
    # the same request and setpoint again: replays
    assert adm.check_request(fields, req.key_id, req.signature).code == REPLAYED
    assert ctl.check_setpoint(ss.fields, ss.key_id, ss.signature).code == REPLAYED
    adm.close()

    # admission restart: the nonce store and the sequence survive
    adm2 = AdmissionAuth(paths, namespace='/inverter', pairing_token='pair-1')
    assert adm2.check_request(fields, req.key_id, req.signature).code == REPLAYED
    sr2 = sign(keyset.operator, RequestFields(3100.0, -600.0, namespace='/inverter'))
    assert adm2.check_request(sr2.fields, sr2.key_id, sr2.signature) is None
    ss2 = adm2.sign_setpoint(_setpoint(sr2.fields, sr2.key_id, 1))
    assert ss2.fields.sequence > ss.fields.sequence
    assert ctl.check_setpoint(ss2.fields, ss2.key_id, ss2.signature) is None
    adm2.close()

    # controller restart: the setpoints recorded before it are refused, new ones pass
    ctl2 = ControllerAuth(paths, namespace='/inverter', pairing_token='pair-1',
                          not_before_ns=ss2.fields.stamp_ns + 1)
    assert ctl2.check_setpoint(ss2.fields, ss2.key_id, ss2.signature).code == REPLAYED
    adm3 = AdmissionAuth(paths, namespace='/inverter', pairing_token='pair-1')
    ss3 = adm3.sign_setpoint(_setpoint(sr2.fields, sr2.key_id, 2))
    assert ctl2.check_setpoint(ss3.fields, ss3.key_id, ss3.signature) is None
    adm3.close()


def test_a_second_suite_refuses_what_the_first_accepted(keyset):
    """Same key set, two namespaces: cross-suite replay of a request or a setpoint."""
    paths = keyset.paths
    a1 = AdmissionAuth(paths, namespace='/inv1', pairing_token='p1')
    a2 = AdmissionAuth(paths, namespace='/inv2', pairing_token='p2')
    c2 = ControllerAuth(paths, namespace='/inv2', pairing_token='p2')
    sr = sign(keyset.operator, RequestFields(1.0, 2.0, namespace='/inv1'))
    assert a1.check_request(sr.fields, sr.key_id, sr.signature) is None
    assert a2.check_request(sr.fields, sr.key_id, sr.signature).code == WRONG_NAMESPACE
    ss = a1.sign_setpoint(_setpoint(sr.fields, sr.key_id))
    assert c2.check_setpoint(ss.fields, ss.key_id, ss.signature).code == WRONG_NAMESPACE
    moved = dataclasses.replace(ss.fields, namespace='/inv2', pairing_token='p2')
    assert c2.check_setpoint(moved, ss.key_id, ss.signature).code == BAD_SIGNATURE
    assert state_file(paths.keys_dir, '/inv1', 'nonces') != state_file(paths.keys_dir, '/inv2',
                                                                        'nonces')
    a1.close()
    a2.close()


def test_requests_from_an_untrusted_operator_and_setpoints_from_another_admission(keyset,
                                                                                   tmp_path):
    other = ephemeral_keyset(tmp_path / 'other')
    adm = AdmissionAuth(keyset.paths, namespace='/inverter')
    ctl = ControllerAuth(keyset.paths, namespace='/inverter', pairing_token='')
    sr = sign(other.operator, RequestFields(1.0, 2.0))
    assert adm.check_request(sr.fields, sr.key_id, sr.signature).code == UNKNOWN_KEY
    assert adm.check_request(sr.fields, '', b'').code == UNSIGNED
    f = dataclasses.replace(_setpoint(sr.fields, sr.key_id), namespace='/inverter', sequence=1,
                            stamp_ns=time.time_ns())
    forged = sign(other.admission, f)
    assert ctl.check_setpoint(forged.fields, forged.key_id, forged.signature).code == UNKNOWN_KEY
    # the other admission's signature presented under this admission's key id
    assert ctl.check_setpoint(forged.fields, ctl.verifier.key_id,
                              forged.signature).code == BAD_SIGNATURE
    adm.close()


def test_missing_keys_are_one_line_start_up_errors(tmp_path):
    paths = KeyPaths.resolve(tmp_path / 'none', env={})
    with pytest.raises(KeyFileError, match='does not exist') as ei:
        AdmissionAuth(paths, namespace='/inverter')
    assert '\n' not in str(ei.value)
    with pytest.raises(KeyFileError, match='admission public key .* does not exist'):
        ControllerAuth(paths, namespace='/inverter', pairing_token='')
    with pytest.raises(KeyFileError, match='operator key .* ./run keys init'):
        load_private_key(paths.operator_key, what='operator key')
    init_keys(tmp_path / 'none')
    (tmp_path / 'none' / 'admission.key').chmod(0o644)
    with pytest.raises(KeyFileError, match='chmod 600'):
        AdmissionAuth(paths, namespace='/inverter')
