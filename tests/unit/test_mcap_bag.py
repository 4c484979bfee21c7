"""inv_bag.mcap_bag, msg_schemas, qos, integrity: the file format, read back by two independent readers.

Readers: ``rosbags`` (AnyReader: parses the ros2msg schema text, decodes CDR itself)
and ``mcap_ros2.decoder`` (DecoderFactory). Plus recovery and check_bag on files cut
at several byte offsets.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

pytest.importorskip('rclpy')
from rclpy.serialization import serialize_message  # noqa: E402

from inv_bag import integrity, mcap_bag as mb, msg_schemas, qos  # noqa: E402
from inv_interfaces.msg import Command, Decision, Measurement  # noqa: E402

N_MEAS = 400
T0 = 1_700_000_000_000_000_000
QOS = [qos.QosProfile('keep_last', 1000, 'reliable', 'volatile')]
TOPICS = {
    '/inverter/measurement': 'inv_interfaces/msg/Measurement',
    '/inverter/command': 'inv_interfaces/msg/Command',
    '/admission/decisions': 'inv_interfaces/msg/Decision',
    '/inverter/truth': 'inv_interfaces/msg/VoltageTruth',   # registered, no messages
}
QOS_KEYS = ['history', 'depth', 'reliability', 'durability', 'deadline', 'lifespan',
            'liveliness', 'liveliness_lease_duration', 'avoid_ros_namespace_conventions']


def _measurement(k: int) -> Measurement:
    m = Measurement(step=k, run_id=7, ts=1e-4, p=900.0 + k, q=-0.5 * k, vg=110.0)
    m.header.stamp.sec, m.header.stamp.nanosec = 1000 + k // 10, (k % 10) * 100_000_000
    return m


def _write_bag(path: Path, *, chunk_size: int = 16 * 1024, finish: bool = True):
    """A bag with measurements, commands, two decisions; returns (writer, expected)."""
    w = mb.BagWriter(path, chunk_size=chunk_size)
    ids = {t: w.add_topic(t, ty, offered_qos_profiles=QOS) for t, ty in TOPICS.items()}
    expected = []
    for k in range(N_MEAS):
        log = T0 + 2 * k * 1000
        w.write(ids['/inverter/measurement'], serialize_message(_measurement(k)), log, log - 50)
        expected.append(('/inverter/measurement', k, log, log - 50))
        c = Command(step=k, run_id=7, u_p=1.5 * k, certificate_id=f'cert-{k % 3}')
        w.write(ids['/inverter/command'], serialize_message(c), log + 1000, log + 900)
        expected.append(('/inverter/command', k, log + 1000, log + 900))
    for i in range(2):
        d = Decision(request_seq=i, p_ref_requested=900.0, q_ref_requested=100.0,
                     mode_requested='sampled', admitted=bool(i), error='')
        d.certificate.id = f'c{i}'
        d.certificate.x_ref = [900.0, 100.0]
        log = T0 + 10**9 + i
        w.write(ids['/admission/decisions'], serialize_message(d), log, log - 7)
        expected.append(('/admission/decisions', i, log, log - 7))
    if finish:
        w.finish()
    return w, expected


@pytest.fixture(scope='module')
def bag(tmp_path_factory):
    path = tmp_path_factory.mktemp('bag') / 'run.mcap'
    _, expected = _write_bag(path)
    return path, expected


# --- schema text ----------------------------------------------------------------------

def test_schema_text_is_msg_text_then_each_dependency_once_depth_first():
    text = msg_schemas.schema_text('inv_interfaces/msg/Decision')
    sep = '\n' + '=' * 80 + '\nMSG: '
    parts = text.split(sep)
    names = [p.split('\n', 1)[0] for p in parts[1:]]
    # Decision -> Certificate -> PlantParams, PlanSegment (sorted), then std_msgs/Header -> Time
    assert names == ['inv_interfaces/Certificate', 'inv_interfaces/PlantParams',
                     'inv_interfaces/PlanSegment', 'std_msgs/Header', 'builtin_interfaces/Time']
    share = Path(msg_schemas._share_file('inv_interfaces', 'msg/Decision.msg', msg_schemas.search_prefixes(None)))
    assert parts[0] == share.read_text()          # nothing stripped
    assert text.count('MSG: std_msgs/Header') == 1


def test_schema_text_matches_mcap_ros2_expectations_for_generic_types():
    # any installed type works (no hard-coded list), e.g. std_msgs/String: no dependency
    assert 'MSG:' not in msg_schemas.schema_text('std_msgs/msg/String')
    with pytest.raises(msg_schemas.DefinitionNotFoundError):
        msg_schemas.schema_text('inv_interfaces/msg/NoSuchType')


def test_type_hash_from_type_description_json():
    h = msg_schemas.type_hash('inv_interfaces/msg/Measurement')
    assert h.startswith('RIHS01_') and len(h) == len('RIHS01_') + 64
    assert msg_schemas.type_hash('inv_interfaces/msg/NoSuchType') == ''


def test_qos_yaml_has_the_rosbag2_shape():
    text = qos.qos_profiles_yaml(QOS * 2)
    items = yaml.safe_load(text)
    assert len(items) == 2 and list(items[0]) == QOS_KEYS
    assert items[0]['deadline'] == {'sec': 9223372036, 'nsec': 854775807}
    assert text.startswith('- history: keep_last\n  depth: 1000\n')
    assert qos.qos_profiles_yaml([]) == '[]'


# --- reader 1: mcap + mcap_ros2.decoder -----------------------------------------------

def test_mcap_ros2_decoder_reads_everything(bag):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    path, expected = bag
    with open(path, 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        header = reader.get_header()
        assert header.profile == 'ros2'
        summary = reader.get_summary()
        assert summary.statistics.message_count == len(expected)
        assert summary.statistics.chunk_count > 1             # small chunks
        channels = {c.topic: c for c in summary.channels.values()}
        assert set(channels) == set(TOPICS)
        for topic, ch in channels.items():
            schema = summary.schemas[ch.schema_id]
            assert schema.name == TOPICS[topic] and schema.encoding == 'ros2msg'
            assert ch.message_encoding == 'cdr'
            assert set(ch.metadata) == {'offered_qos_profiles', 'topic_type_hash'}
            assert ch.metadata['topic_type_hash'] == msg_schemas.type_hash(TOPICS[topic])
            assert list(yaml.safe_load(ch.metadata['offered_qos_profiles'])[0]) == QOS_KEYS
        assert len(summary.schemas) == len(TOPICS)
        assert all(ci.compression == 'zstd' for ci in summary.chunk_indexes)
        per = summary.statistics.channel_message_counts
        assert per.get(channels['/inverter/truth'].id, 0) == 0
        got = []
        seqs = {}
        for schema, channel, message, decoded in reader.iter_decoded_messages(
                log_time_order=False):
            key = decoded.step if channel.topic != '/admission/decisions' \
                else decoded.request_seq
            got.append((channel.topic, key, message.log_time, message.publish_time))
            seqs.setdefault(channel.topic, []).append(message.sequence)
            if channel.topic == '/inverter/measurement':
                assert decoded.p == pytest.approx(900.0 + decoded.step, abs=1e-12)
                assert decoded.header.stamp.sec == 1000 + decoded.step // 10
            if channel.topic == '/admission/decisions':
                assert decoded.certificate.id == f'c{decoded.request_seq}'
                assert list(decoded.certificate.x_ref) == pytest.approx([900.0, 100.0])
        assert got == expected
        assert seqs['/inverter/command'] == list(range(1, N_MEAS + 1))
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        rosbag2 = yaml.safe_load(meta['rosbag2']['serialized_metadata'])
        assert rosbag2['version'] == 9 and rosbag2['message_count'] == len(expected)


# --- reader 2: rosbags ------------------------------------------------------------------

def test_rosbags_anyreader_parses_schema_and_decodes(bag):
    from rosbags.highlevel import AnyReader
    path, expected = bag
    with AnyReader([path]) as reader:
        conns = {c.topic: c for c in reader.connections}
        assert set(conns) == set(TOPICS)
        for topic, c in conns.items():
            assert c.msgtype == TOPICS[topic]
            assert c.ext.serialization_format == 'cdr'
            qos = c.ext.offered_qos_profiles
            assert len(qos) == 1 and qos[0].depth == 1000
            assert qos[0].reliability.name == 'RELIABLE'
        assert conns['/inverter/measurement'].msgcount == N_MEAS
        assert conns['/inverter/truth'].msgcount == 0
        got = []
        for conn, timestamp, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            key = msg.request_seq if conn.topic == '/admission/decisions' else msg.step
            got.append((conn.topic, key, timestamp))
            if conn.topic == '/inverter/command':
                assert msg.certificate_id == f'cert-{msg.step % 3}'
                assert msg.u_p == pytest.approx(1.5 * msg.step, abs=1e-12)
        assert got == sorted([(t, k, log) for t, k, log, _ in expected], key=lambda r: r[2])


# --- our own reader, closing ------------------------------------------------------------

def test_open_bag_and_idempotent_close(tmp_path, bag):
    path, expected = bag
    with integrity.open_bag(path) as b:
        assert b.topics() == TOPICS
        assert sum(b.counts().values()) == len(expected)
        assert len(list(b.messages(['/admission/decisions']))) == 2
    w = mb.BagWriter(tmp_path / 'x.mcap')
    cid = w.add_topic('/a', 'std_msgs/msg/String')
    w.close()
    w.close()
    assert w.write(cid, b'\x00\x01\x00\x00\x01\x00\x00\x00\x00\x00\x00\x00', 1, 1) is False
    assert w.dropped_after_close == 1
    with pytest.raises(ValueError, match='closed'):
        w.add_topic('/b', 'std_msgs/msg/String')


@pytest.mark.parametrize('topic,type_name,match', [
    ('relative', 'std_msgs/msg/String', 'absolute'),
    ('/a', 'not-a-type', 'pkg/msg/Type'),
])
def test_add_topic_refuses_bad_names(tmp_path, topic, type_name, match):
    with mb.BagWriter(tmp_path / 'x.mcap') as w, pytest.raises(ValueError, match=match):
        w.add_topic(topic, type_name)


def test_threads_writing_at_once_lose_nothing(tmp_path):
    import threading
    path = tmp_path / 'threads.mcap'
    w = mb.BagWriter(path, chunk_size=8192)
    data = serialize_message(_measurement(1))
    ids = [w.add_topic(f'/t{i}', 'inv_interfaces/msg/Measurement') for i in range(4)]

    def pump(cid):
        for k in range(2000):
            w.write(cid, data, T0 + k, T0 + k)
    threads = [threading.Thread(target=pump, args=(c,)) for c in ids]
    for t in threads:
        t.start()
    for t in threads:
        t.join(10)
    w.close()
    with integrity.open_bag(path) as b:
        assert b.counts() == {f'/t{i}': 2000 for i in range(4)}


# --- truncation, check_bag, recovery ----------------------------------------------------

@pytest.fixture(scope='module')
def unfinished(tmp_path_factory):
    """Bytes of a bag whose writer never finished (as after SIGKILL) + expected msgs."""
    path = tmp_path_factory.mktemp('cut') / 'unfinished.mcap'
    w, expected = _write_bag(path, chunk_size=8 * 1024, finish=False)
    w._writer.flush()            # finished chunks are on disk, like a killed recorder's
    data = path.read_bytes()
    w._sink.close()
    complete = tmp_path_factory.mktemp('full') / 'complete.mcap'
    _write_bag(complete, chunk_size=8 * 1024)
    return data, complete.read_bytes(), expected


@pytest.mark.parametrize('fraction', [0.0, 0.01, 0.3, 0.5, 0.77, 0.99, 1.0])
def test_check_and_recover_a_cut_file(tmp_path, unfinished, fraction):
    data, _, expected = unfinished
    cut = max(4, int(len(data) * fraction))
    src = tmp_path / 'cut.mcap'
    src.write_bytes(data[:cut])
    check = integrity.check_bag(src)
    assert not check.complete and check.readable_until <= cut
    assert 'truncated' in check.reason and 'recover' in check.reason
    with pytest.raises(integrity.TruncatedBagError, match='truncated') as err:
        integrity.open_bag(src)
    assert isinstance(err.value, ValueError)

    report = integrity.recover(src, tmp_path / 'fixed.mcap')
    assert not report.source_complete and report.readable_until == check.readable_until
    if report.message_count == 0:     # nothing readable: no output file at all
        assert report.output is None and not (tmp_path / 'fixed.mcap').exists()
        assert not list(tmp_path.glob('fixed.mcap*'))
        assert 'no file was written' in str(report)
        return
    fixed = integrity.check_bag(tmp_path / 'fixed.mcap')
    assert fixed.complete and fixed.message_count == report.message_count
    # what was recovered is a prefix, per topic, of what was written, times intact
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    with open(tmp_path / 'fixed.mcap', 'rb') as f:
        got = [(c.topic, getattr(m, 'step', getattr(m, 'request_seq', None)), msg.log_time,
                msg.publish_time)
               for _, c, msg, m in make_reader(
                   f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
                       log_time_order=False)]
    assert got == expected[:len(got)]
    assert sum(report.counts.values()) == len(got)
    if fraction == 1.0:   # every finished chunk is readable: only the open chunk is lost
        assert len(got) > 0.8 * len(expected)


def test_recover_a_complete_file_copies_everything(tmp_path, unfinished):
    _, complete, expected = unfinished
    src = tmp_path / 'ok.mcap'
    src.write_bytes(complete)
    assert integrity.check_bag(src).complete
    report = integrity.recover(src, tmp_path / 'copy.mcap')
    assert report.source_complete and report.message_count == len(expected)
    from rosbags.highlevel import AnyReader
    with AnyReader([tmp_path / 'copy.mcap']) as reader:
        assert sum(c.msgcount for c in reader.connections) == len(expected)
        assert {c.topic for c in reader.connections} == set(TOPICS)


def test_recovered_file_keeps_channel_metadata(tmp_path, unfinished):
    data, _, _ = unfinished
    src = tmp_path / 'cut.mcap'
    src.write_bytes(data)
    integrity.recover(src, tmp_path / 'fixed.mcap')
    with integrity.open_bag(tmp_path / 'fixed.mcap') as b:
        for ch in b.summary.channels.values():
            assert set(ch.metadata) == {'offered_qos_profiles', 'topic_type_hash'}
            assert b.summary.schemas[ch.schema_id].encoding == 'ros2msg'


def test_not_an_mcap_file_is_refused(tmp_path):
    p = tmp_path / 'junk.mcap'
    p.write_bytes(b'hello world, not a bag')
    with pytest.raises(ValueError, match='not an MCAP'):
        integrity.check_bag(p)
    with pytest.raises(FileNotFoundError):
        integrity.open_bag(tmp_path / 'missing.mcap')


@pytest.mark.parametrize('compression', ['zstd', 'none'])
def test_fast_add_message_writes_the_same_file_as_the_library(tmp_path, compression):
    """The adapter's add_message must be byte-identical to mcap's own public path."""
    import random

    from mcap.writer import CompressionType, Writer

    from inv_bag._mcap_fast import FastWriter

    def write(cls, path):
        rng = random.Random(5)
        with open(path, 'wb') as f:
            w = cls(f, chunk_size=4096, compression=getattr(CompressionType, compression.upper()))
            w.start(profile='ros2', library='t')
            s = w.register_schema('a/msg/B', 'ros2msg', b'int32 x')
            chans = [w.register_channel(f'/t{i}', 'cdr', s, {}) for i in range(3)]
            for i in range(3000):
                t = 1_000_000 + rng.randrange(10**6)      # out-of-order times too
                w.add_message(chans[i % 3], t, bytes(rng.randrange(256) for _ in range(i % 40)),
                              t - 5, i)
            w.finish()
        return path.read_bytes()

    assert write(FastWriter, tmp_path / 'fast.mcap') == write(Writer, tmp_path / 'lib.mcap')


def test_fast_path_adapter_refuses_another_mcap(monkeypatch, tmp_path):
    """The private-state adapter names the pinned mcap and fails loudly on any other."""
    import io

    from mcap.writer import CompressionType, Writer

    from inv_bag import _mcap_fast

    assert _mcap_fast._version() == _mcap_fast.PINNED_VERSION, (
        f'mcap {_mcap_fast._version()} is installed, the adapter is for '
        f'{_mcap_fast.PINNED_VERSION}: re-check FastWriter.add_message')
    w = Writer(io.BytesIO(), chunk_size=4096, compression=CompressionType.NONE)
    w.start(profile='ros2', library='t')
    _mcap_fast.check_library(w)                   # every private name it uses exists
    monkeypatch.setattr(_mcap_fast, '_version', lambda: '9.9.9')
    with pytest.raises(RuntimeError, match='9.9.9'):
        _mcap_fast.check_library()
    with pytest.raises(RuntimeError, match='9.9.9'):
        mb.BagWriter(tmp_path / 'x.mcap')
    monkeypatch.setattr(_mcap_fast, '_version', lambda: _mcap_fast.PINNED_VERSION)

    class Renamed:          # a writer whose private layout changed
        _Writer__statistics = None
        _Writer__maybe_finalize_chunk = None
    with pytest.raises(RuntimeError, match='_Writer__chunk_builder'):
        _mcap_fast.check_library(Renamed())


def test_empty_file_is_called_empty_and_recover_writes_nothing(tmp_path, capsys):
    src = tmp_path / 'zero.mcap'
    src.write_bytes(b'')
    check = integrity.check_bag(src)
    assert not check.complete and 'empty' in check.reason and 'truncated' not in check.reason
    assert str(src) in check.reason
    with pytest.raises(integrity.EmptyBagError, match='empty'):
        integrity.open_bag(src)
    report = integrity.recover(src, tmp_path / 'out.mcap')
    assert report.message_count == 0 and report.output is None
    assert not list(tmp_path.glob('out.mcap*'))
    assert 'empty' in str(report) and str(src) in str(report)
    from inv_bag.replay import EXIT_ERROR, main
    assert main([str(src), '--recover', str(tmp_path / 'out.mcap')]) == EXIT_ERROR
    err = capsys.readouterr().err
    assert str(src) in err and 'not written' in err and not (tmp_path / 'out.mcap').exists()


@pytest.mark.parametrize('content', [b'not a bag at all', b'\x89MCAP0\r\n' + b'\x01' * 3])
def test_errors_name_the_path(tmp_path, content):
    src = tmp_path / 'odd.mcap'
    src.write_bytes(content)
    if content.startswith(mb.MAGIC):
        report = integrity.recover(src, tmp_path / 'out.mcap')
        assert str(src) in str(report) and report.output is None
    else:
        with pytest.raises(ValueError, match=str(src)):
            integrity.check_bag(src)
        with pytest.raises(ValueError, match=str(src)):
            integrity.recover(src, tmp_path / 'out.mcap')
    with pytest.raises(FileNotFoundError, match='missing.mcap'):
        integrity.recover(tmp_path / 'missing.mcap', tmp_path / 'out.mcap')


def test_decoding_stopped_early_gives_a_reason():
    from mcap.exceptions import McapError
    assert integrity._why(McapError()) == 'McapError (no detail given)'
    assert integrity._why(ValueError('bad crc')) == 'ValueError: bad crc'
