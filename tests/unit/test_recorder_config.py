"""The recorder's configuration (inv_bag.recorder_config): parsed and checked without ROS."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from inv_bag.recorder_config import (DEFAULT_TOPICS, PARAMS, RecorderConfig,
                                     RecorderConfigError, bag_path, config_from_values,
                                     describe, parse_topic, topic_spec, validate_config)

GOOD = {'output': 'bags/x.mcap', 'topics': ['/a:std_msgs/msg/String', '/b'], 'qos_depth': 10,
        'reliability': 'best_effort', 'chunk_size': 4096, 'compression': 'lz4',
        'flush_period': 0.0, 'discovery_period': 0.5, 'source_timestamps': False,
        'max_bag_size': 0, 'max_bag_duration': 0.0, 'batch': 1, 'status_period': 0.0}


def test_params_name_every_field_of_the_config_in_its_order():
    assert [p.name for p in PARAMS] == [f.name for f in dataclasses.fields(RecorderConfig)]
    for p in PARAMS:
        assert p.kind in ('str', 'strings', 'int', 'float', 'bool'), p
        assert (p.low is None) == (p.high is None), p
        if p.low is not None:
            assert p.kind in ('int', 'float') and p.low <= p.high, p


def test_defaults_of_the_config_pass_every_check():
    cfg = RecorderConfig(output='', topics=tuple(parse_topic(s) for s in DEFAULT_TOPICS))
    assert validate_config(cfg) == []
    for p in PARAMS:         # the defaults lie inside the descriptors' ranges
        v = getattr(cfg, p.name)
        if p.low is not None:
            assert p.low <= v <= p.high, (p.name, v)


@pytest.mark.parametrize('spec, expected', [
    ('/t:pkg/msg/T', ('/t', 'pkg/msg/T')),
    ('/t:pkg/T', ('/t', 'pkg/msg/T')),
    (' /t : pkg/msg/T ', ('/t', 'pkg/msg/T')),
    ('/t', ('/t', None)),
    ('/t:', ('/t', None)),
    (('/t', 'pkg/T'), ('/t', 'pkg/msg/T')),
    (('/t', None), ('/t', None)),
])
def test_parse_topic(spec, expected):
    assert parse_topic(spec) == expected


@pytest.mark.parametrize('spec, expected', [
    ('/t:pkg/msg/T', '/t:pkg/msg/T'), (('/t', 'pkg/msg/T'), '/t:pkg/msg/T'),
    (('/t', None), '/t'), (('/t', ''), '/t')])
def test_topic_spec_is_the_parameters_spelling(spec, expected):
    assert topic_spec(spec) == expected
    assert parse_topic(topic_spec(spec)) == parse_topic(spec)


def test_a_good_configuration_is_parsed():
    cfg = config_from_values(GOOD)
    assert cfg.topics == (('/a', 'std_msgs/msg/String'), ('/b', None))
    assert (cfg.qos_depth, cfg.reliability, cfg.compression, cfg.batch) == \
        (10, 'best_effort', 'lz4', 1)
    assert not cfg.split


@pytest.mark.parametrize('change, words', [
    ({'topics': []}, 'topics is empty'),
    ({'topics': ['relative:std_msgs/msg/String']}, 'must be an absolute name'),
    ({'topics': ['/a', '/a']}, 'listed twice'),
    ({'topics': ['/a:a/b/c/d']}, 'must be pkg/msg/Type'),
    ({'qos_depth': 0}, 'qos_depth must be >= 1'),
    ({'reliability': 'sometimes'}, 'reliability must be one of'),
    ({'chunk_size': 100}, 'chunk_size must be in [4096, 67108864]'),
    ({'compression': 'gzip'}, 'compression must be one of'),
    ({'flush_period': -1.0}, 'flush_period must be >= 0'),
    ({'flush_period': float('nan')}, 'flush_period must be >= 0'),
    ({'discovery_period': 0.0}, 'discovery_period must be > 0'),
    ({'max_bag_size': 100}, 'max_bag_size must be 0 (no limit) or >= chunk_size (4096 B)'),
    ({'max_bag_duration': -1.0}, 'max_bag_duration must be >= 0'),
    ({'status_period': -1.0}, 'status_period must be >= 0'),
    ({'batch': 0}, 'batch must be in [1, 100000]'),
])
def test_a_bad_configuration_is_refused_naming_the_cause(change, words):
    with pytest.raises(RecorderConfigError) as err:
        config_from_values({**GOOD, **change})
    assert str(err.value).startswith('recorder parameters refused: '), str(err.value)
    assert words in str(err.value), str(err.value)
    assert isinstance(err.value, ValueError)


def test_every_reason_is_given_at_once():
    with pytest.raises(RecorderConfigError) as err:
        config_from_values({**GOOD, 'qos_depth': 0, 'batch': 0})
    assert 'qos_depth' in str(err.value) and 'batch' in str(err.value), str(err.value)


@pytest.mark.parametrize('drop, add', [('batch', None), (None, 'bacth')])
def test_a_missing_or_unknown_parameter_is_refused(drop, add):
    values = {k: v for k, v in GOOD.items() if k != drop}
    if add:
        values[add] = 1
    with pytest.raises(RecorderConfigError, match=drop or add):
        config_from_values(values)


@pytest.mark.parametrize('output, size, duration, path', [
    ('bags/x.mcap', 0, 0.0, 'bags/x.mcap'),
    ('bags/x.mcap', 10**6, 0.0, 'bags/x'),
    ('bags/x.mcap', 0, 5.0, 'bags/x'),
    ('bags/x', 10**6, 0.0, 'bags/x'),
])
def test_bag_path_is_a_directory_for_a_split_recording(output, size, duration, path):
    cfg = config_from_values({**GOOD, 'output': output, 'max_bag_size': size,
                              'max_bag_duration': duration})
    assert bag_path(cfg) == Path(path)
    assert cfg.split == bool(size or duration)


def test_the_default_output_is_a_free_name_under_bags(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cfg = config_from_values({**GOOD, 'output': ''})
    first = bag_path(cfg)
    assert first.parent == Path('bags') and first.name.startswith('run_') \
        and first.suffix == '.mcap', first
    first.parent.mkdir()
    first.write_bytes(b'')
    second = bag_path(cfg)
    assert second != first and second.parent == Path('bags'), (first, second)


def test_describe_names_the_file_and_the_split():
    one = config_from_values(GOOD)
    assert describe(one, Path('bags/x.mcap'), Path('bags/x.mcap')) == \
        'recording 2 topics to bags/x.mcap (depth 10, lz4 chunks of 4096 B)'
    split = config_from_values({**GOOD, 'max_bag_size': 2_000_000, 'max_bag_duration': 5.0})
    assert describe(split, Path('bags/x'), Path('bags/x/x_0.mcap')) == \
        ('recording 2 topics to bags/x/x_0.mcap (depth 10, lz4 chunks of 4096 B; split into '
         'bags/x/x_<n>.mcap at 2 MB or 5 s per file)')
