"""inv_sunspec: maps from pysunspec2's model JSON, the codec, the paper's quantities, device file."""

from __future__ import annotations

import math

import pytest
from sunspec2 import mb as ss_mb

from inv_sunspec.codec import (ModelValues, decode_raw, encode_raw, int_range, quantise, scaled,
                               unimplemented)
from inv_sunspec.der import (SETPOINT_POINTS, VARS, WATTS, autonomy_refusals, read_measurement,
                             read_setpoint, rms_to_amplitude, setpoint_raw)
from inv_sunspec.device_file import DeviceFileError, device_file_from
from inv_sunspec.models import (END_MODEL_ID, MARKER, VENDOR_MODEL_ID, SunSpecError, device_layout,
                                model_definition, model_map)


def _offsets_from_json(model_id):
    """Independent walk of the JSON: offsets by summing sizes in file order."""
    d = model_definition(model_id)
    out, off = {}, 0

    def walk(g, prefix):
        nonlocal off
        for p in g.get('points', []):
            out[prefix + p['name']] = off
            off += int(p['size'])
        for sub in g.get('groups', []):
            walk(sub, prefix + sub['name'] + '.')
    walk(d['group'], '')
    return out, off


@pytest.mark.parametrize('mid', [1, 701, 702, 704, VENDOR_MODEL_ID])
def test_model_maps_follow_the_json(mid):
    m = model_map(mid)
    offs, total = _offsets_from_json(mid)
    assert {n: p.offset for n, p in m.points.items()} == offs, f'model {mid}: offsets differ'
    assert m.length == total - 2, f'model {mid}: L {m.length} != {total - 2}'


def test_known_lengths_and_setpoint_points():
    # lengths pysunspec2 1.3.7 gives (L = registers after ID and L)
    assert (model_map(1).length, model_map(701).length, model_map(702).length,
            model_map(704).length) == (66, 153, 50, 65)
    m = model_map(704)
    for name in SETPOINT_POINTS:
        assert m.point(name).writable, f'704 {name} should be writable'
    assert m.point('WSet').offset < m.point('VarSet').offset
    assert m.point('WSet').sf == 'WSet_SF' and m.point('VarSet').sf == 'VarSet_SF'
    assert m.point('WSetMod').symbols['WATTS'] == WATTS
    assert m.point('VarSetMod').symbols['VARS'] == VARS


def test_layout_marker_and_end():
    lay = device_layout([1, 701, 704])
    assert lay.base == 40000 and lay.addresses[1] == 40002
    assert lay.addresses[701] == 40002 + 68
    assert lay.end_address == lay.addresses[704] + 67
    assert MARKER == tuple(int.from_bytes(b'SunS'[i:i + 2], 'big') for i in (0, 2))
    assert END_MODEL_ID == 0xFFFF
    with pytest.raises(SunSpecError, match='model 1'):
        device_layout([701])
    with pytest.raises(SunSpecError, match='base register'):
        device_layout([1], base=123)
    with pytest.raises(SunSpecError, match='twice'):
        device_layout([1, 701, 701])


@pytest.mark.parametrize('ptype', ['int16', 'uint16', 'int32', 'uint32', 'uint64', 'enum16',
                                   'sunssf', 'bitfield32'])
def test_sentinels_are_pysunspec2s(ptype):
    size = ss_mb.point_type_info[ptype].len
    from inv_sunspec.models import PointDef
    p = PointDef('X', 0, size, ptype)
    regs = unimplemented(p)
    assert decode_raw(p, regs) is None, f'{ptype}: sentinel not read as "not implemented"'
    lo, hi = int_range(p)
    for v in (lo, hi, 0 if lo <= 0 <= hi else lo):
        assert decode_raw(p, encode_raw(p, v)) == v, f'{ptype}: {v} does not round-trip'
    sentinel = ss_mb.unimpl_value.get(ptype)
    if sentinel is not None:
        with pytest.raises(SunSpecError, match='not implemented|outside'):
            encode_raw(p, sentinel)
    with pytest.raises(SunSpecError):
        encode_raw(p, hi + 1)


def test_quantise_certifies_the_written_value():
    p = model_map(704).point('WSet')
    assert quantise(p, 1234.567, -2) == 123457
    assert scaled(123457, -2) == pytest.approx(1234.57)
    assert quantise(p, -0.004, -2) == 0
    for bad in (math.nan, math.inf, 'x', True):
        with pytest.raises(SunSpecError):
            quantise(p, bad, -2)
    with pytest.raises(SunSpecError, match='does not fit'):
        quantise(model_map(701).point('W'), 1e6, 0)
    with pytest.raises(SunSpecError, match='scale factor'):
        quantise(p, 1.0, 11)


def _values(mid, **raw):
    m = model_map(mid)
    regs = [0] * m.size
    for p in m.points.values():
        if p.type != 'pad':
            regs[p.offset:p.offset + p.size] = encode_raw(p, None)
    mv = ModelValues(m, regs)
    for name, v in raw.items():
        p = m.point(name)
        mv.regs[p.offset:p.offset + p.size] = encode_raw(p, v)
    return mv


def test_measurement_rms_to_amplitude_and_scale_factors():
    mv = _values(701, W=12345, Var=-500, LNV=7778, W_SF=-1, Var_SF=-1, V_SF=-2)
    r = read_measurement(mv)
    assert (r.p, r.q) == (pytest.approx(1234.5), pytest.approx(-50.0))
    assert r.vg == pytest.approx(77.78 * math.sqrt(2)) and rms_to_amplitude(1.0) == math.sqrt(2)
    assert r.hz is None
    ll = _values(701, W=0, Var=0, LLV=13472, W_SF=0, Var_SF=0, V_SF=-2)
    assert read_measurement(ll).vg == pytest.approx(134.72 / math.sqrt(3) * math.sqrt(2))
    with pytest.raises(SunSpecError, match='Var is not implemented'):
        read_measurement(_values(701, W=1, LNV=7778, W_SF=0, V_SF=-2))
    with pytest.raises(SunSpecError, match='scale factor of W'):
        read_measurement(_values(701, W=1, Var=1, LNV=7778, V_SF=-2))
    with pytest.raises(SunSpecError, match='neither LNV nor LLV'):
        read_measurement(_values(701, W=1, Var=1, W_SF=0, Var_SF=0))


def test_setpoint_raw_and_read_back():
    mv = _values(704, WSet_SF=-2, VarSet_SF=-1, WSetEna=0, VarSetEna=0)
    raw, p, q = setpoint_raw(mv, 1000.004, -250.06)
    assert raw == {'WSetEna': 1, 'WSetMod': WATTS, 'WSet': 100000, 'VarSetEna': 1,
                   'VarSetMod': VARS, 'VarSet': -2501}
    assert (p, q) == (pytest.approx(1000.0), pytest.approx(-250.1))
    for name, v in raw.items():
        pt = mv.model.point(name)
        mv.regs[pt.offset:pt.offset + pt.size] = encode_raw(pt, v)
    assert read_setpoint(mv) == (pytest.approx(p), pytest.approx(q))
    with pytest.raises(SunSpecError, match='scale factor of WSet'):
        setpoint_raw(_values(704, VarSet_SF=0), 1.0, 1.0)


def test_autonomy_refusals():
    assert autonomy_refusals(_values(704)) == []
    got = autonomy_refusals(_values(704, WSetEnaRvrt=1, WRmp=10))
    assert any('WSetEnaRvrt' in r for r in got) and any('WRmp' in r for r in got), got


def test_device_file():
    d = device_file_from({'plant': {'r': 0.1}, 'uncertainty': {'r': 0.1, 'l': 0.05},
                          'delay': 1, 'ts': 1e-3, 'write_delay': 3})
    assert (d.plant.r, d.r_rel, d.l_rel, d.delay, d.write_delay) == (0.1, 0.1, 0.05, 1, 3)
    assert device_file_from(d.as_dict()) == d
    for bad, what in (({'delay': 2}, 'delay'), ({'loop': 'pi'}, 'loop'), ({'x': 1}, 'unknown'),
                      ({'plant': {'r': -1}}, 'PlantParams.r'), ({'plant': {'q': 1}}, 'plant'),
                      ({'uncertainty': {'r': 0.9}}, 'uncertainty.r'), ({'gain': [1, 2]}, 'gain'),
                      ({'write_delay': -1}, 'write_delay'), ({'write_delay': 1.5}, 'write_delay'),
                      ({'grid': {'rate': -1.0}}, 'grid.rate'), ({'grid': 100.0}, 'grid'),
                      ({'grid': {'measurement_error': 0.1}}, 'grid'),
                      ({'grid': {'rate': 1.0, 'x': 1}}, 'grid'), ({'snapshot': 'x'}, 'snapshot')):
        with pytest.raises(DeviceFileError, match=what):
            device_file_from(bad)


def test_device_file_of_a_delayed_device():
    import math
    d = device_file_from({'delay': 1, 'grid': {'rate': 20.0, 'measurement_error': 0.01},
                          'snapshot': 'model_64900'})
    assert (d.delay, d.grid_rate, d.grid_error, d.snapshot) == (1, 20.0, 0.01, 'model_64900')
    assert device_file_from(d.as_dict()) == d
    plain = device_file_from({})
    assert math.isinf(plain.grid_rate) and plain.snapshot is None
    assert 'grid' not in plain.as_dict() and 'snapshot' not in plain.as_dict()


def test_the_snapshot_points_decode_with_their_scale_factors():
    """Vendor model 64900's snapshot (state, V_G, where the command in force came from),
    encoded as the simulated device encodes it, decodes to its values within half a register
    step; a point not implemented is a refusal naming it."""
    from inv_device.config import config_from
    from inv_device.loop import DeviceLoop
    from inv_device.registers import RegisterBank
    from inv_sunspec.der import read_snapshot
    from inv_sunspec.models import VENDOR_MODEL_ID, SunSpecError
    cfg = config_from({'device': {'delay': 1}, 'x0': [100.0, -20.0], 'vg': 108.0})
    loop, bank = DeviceLoop(cfg), RegisterBank(cfg)
    loop.set_reference(400.0, -100.0)
    for _ in range(5):
        s = loop.step()
    bank.refresh(s, 0)
    snap = read_snapshot(bank.model_values(VENDOR_MODEL_ID))
    assert snap.step == 5 and snap.quantisation == pytest.approx((0.005, 0.005))
    assert snap.x == pytest.approx((s.p, s.q), abs=0.005)
    assert snap.vg == pytest.approx(108.0, abs=snap.vg_quantisation)
    assert snap.command_x == pytest.approx((s.cmd_p, s.cmd_q), abs=0.005)
    assert snap.command_reference == (400.0, -100.0)
    # the command in force over step 5 came from step 4's state under the reference then
    assert loop.truth.p[4] == pytest.approx(s.cmd_p) and loop.truth.q[4] == pytest.approx(s.cmd_q)
    bank.set_point(VENDOR_MODEL_ID, 'CmdW', None)
    with pytest.raises(SunSpecError, match='CmdW'):
        read_snapshot(bank.model_values(VENDOR_MODEL_ID))
    with pytest.raises(SunSpecError, match='64900'):
        read_snapshot(bank.model_values(701))
