"""Split recordings (rosbag2's max_bag_size / max_bag_duration): every file a complete bag
that mcap, mcap_ros2 and rosbags open on their own, and nothing lost or doubled across the
splits (checked against what was written, decoded by those independent readers)."""

from __future__ import annotations

import pytest

pytest.importorskip('rclpy')
from rclpy.serialization import serialize_message  # noqa: E402

from inv_bag import integrity, split_bag  # noqa: E402
from inv_interfaces.msg import Command, Measurement  # noqa: E402

T0 = 1_700_000_000_000_000_000
TOPICS = {'/inverter/measurement': 'inv_interfaces/msg/Measurement',
          '/inverter/command': 'inv_interfaces/msg/Command',
          '/inverter/truth': 'inv_interfaces/msg/VoltageTruth'}   # registered, never written


def _write(writer, n: int, *, dt_ns: int, batch: int):
    ids = {t: writer.add_topic(t, ty) for t, ty in TOPICS.items()}
    expected, items = [], []
    for k in range(n):
        log = T0 + k * dt_ns
        m = Measurement(step=k, run_id=3, p=float(k))
        c = Command(step=k, run_id=3, u_p=2.0 * k, certificate_id=f'c{k % 5}')
        items.append((ids['/inverter/measurement'], serialize_message(m), log, log - 10))
        items.append((ids['/inverter/command'], serialize_message(c), log + 1, log - 9))
        expected += [('/inverter/measurement', k, log), ('/inverter/command', k, log + 1)]
        if len(items) >= batch:
            writer.write_many(items)
            items = []
    if items:
        writer.write_many(items)
    writer.close()
    return expected


def _read_mcap(path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    with open(path, 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        got = [(ch.topic, m.step, msg.log_time)
               for _s, ch, msg, m in reader.iter_decoded_messages(log_time_order=True)]
    return summary, got


def _read_rosbags(path):
    from rosbags.highlevel import AnyReader
    with AnyReader([path]) as reader:
        got = [(c.topic, reader.deserialize(raw, c.msgtype).step, t)
               for c, t, raw in reader.messages()]
        topics = {c.topic for c in reader.connections}
    return topics, got


@pytest.mark.parametrize('limits, n, dt_ns, batch', [
    (dict(max_bag_size=40_000), 3000, 1_000_000, 1),
    (dict(max_bag_size=40_000), 3000, 1_000_000, 300),
    (dict(max_bag_duration=0.5), 2000, 1_000_000, 7),
    (dict(max_bag_duration=0.25, max_bag_size=1_000_000), 1000, 1_000_000, 1000),
], ids=['size-each', 'size-batches', 'duration', 'duration-in-one-batch'])
def test_split_files_are_complete_bags_and_lose_nothing(tmp_path, limits, n, dt_ns, batch):
    splits = []
    w = split_bag.SplitBagWriter(tmp_path / 'run', chunk_size=4096, **limits,
                          on_split=lambda *a: splits.append(a))
    expected = _write(w, n, dt_ns=dt_ns, batch=batch)
    files = w.files
    assert len(files) >= 2, 'the limits were chosen to split'
    assert [f.name for f in files] == [f'run_{i}.mcap' for i in range(len(files))]
    assert [s[0] for s in splits] == files[:-1] and [s[3] for s in splits] == files[1:]
    assert split_bag.bag_files(tmp_path / 'run') == files
    from_mcap, from_rosbags = [], []
    for f in files:
        check = integrity.check_bag(f)
        assert check.complete, check.reason
        summary, got = _read_mcap(f)
        assert {c.topic for c in summary.channels.values()} == set(TOPICS)
        assert summary.statistics.message_count == len(got) > 0
        topics, got_rb = _read_rosbags(f)
        assert topics == set(TOPICS) and got_rb == got
        if 'max_bag_duration' in limits:
            span = got[-1][2] - got[0][2]
            assert span < limits['max_bag_duration'] * 1e9
        if 'max_bag_size' in limits and f != files[-1]:
            # split once the finished chunks reach the limit: at most one chunk beyond it
            # (compressed) plus the summary
            assert f.stat().st_size < limits['max_bag_size'] + 4096 + 16_384
        from_mcap += got
        from_rosbags += got_rb
    assert from_mcap == sorted(expected, key=lambda e: e[2]) == from_rosbags
    assert w.counts() == {'/inverter/measurement': n, '/inverter/command': n,
                          '/inverter/truth': 0}
    assert w.bytes_written == sum(f.stat().st_size for f in files)


def test_split_refuses_an_existing_recording_and_bad_limits(tmp_path):
    split_bag.SplitBagWriter(tmp_path / 'r', max_bag_size=10_000).close()
    with pytest.raises(ValueError, match='already holds'):
        split_bag.SplitBagWriter(tmp_path / 'r', max_bag_size=10_000)
    with pytest.raises(ValueError, match='max_bag_size'):
        split_bag.SplitBagWriter(tmp_path / 's', max_bag_size=-1)
    with pytest.raises(ValueError, match='max_bag_duration'):
        split_bag.SplitBagWriter(tmp_path / 't', max_bag_duration=float('nan'))


def test_bag_files_orders_by_index_and_names_what_is_missing(tmp_path):
    d = tmp_path / 'rec'
    d.mkdir()
    for i in (10, 2, 0, 1):
        (d / f'rec_{i}.mcap').write_bytes(b'')
    assert [f.name for f in split_bag.bag_files(d)] == ['rec_0.mcap', 'rec_1.mcap', 'rec_2.mcap',
                                                 'rec_10.mcap']
    with pytest.raises(FileNotFoundError, match='nope'):
        split_bag.bag_files([d / 'rec_0.mcap', tmp_path / 'nope.mcap'])
    (tmp_path / 'empty').mkdir()
    with pytest.raises(FileNotFoundError, match='without .mcap'):
        split_bag.bag_files(tmp_path / 'empty')
