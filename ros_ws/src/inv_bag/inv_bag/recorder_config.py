"""The recorder's configuration (ROS-free): its parameters as data, parsed and checked.

:data:`PARAMS` lists every parameter of the recorder node (name, description, range; all
read-only, set at start); the node declares them with descriptors and hands the values to
:func:`config_from_values`, which parses the topic list and refuses a bad configuration
with every reason at once (:class:`RecorderConfigError`, a ValueError). The file layout
that follows from a configuration (one ``.mcap``, or a directory of split files) is
:func:`bag_path`; the start-up line :func:`describe`. See the recorder node's docstring
for what each parameter does.
"""

from __future__ import annotations

import datetime as _dt
from dataclasses import dataclass
from pathlib import Path

from inv_ros.topics import suite_topics

__all__ = ['DEFAULT_TOPICS', 'PARAMS', 'RecorderConfig', 'RecorderConfigError', 'Param',
           'bag_path', 'config_from_values', 'default_output', 'describe', 'parse_topic',
           'topic_spec', 'validate_config']

#: The suite's topics in its default namespace (names from inv_ros.topics).
DEFAULT_TOPICS = tuple(f'{name}:{type_}' for name, type_ in suite_topics().items())

_COMPRESSIONS = ('zstd', 'lz4', 'none')
_RELIABILITIES = ('reliable', 'best_effort')


class RecorderConfigError(ValueError):
    """A recorder configuration that is refused; the message names every reason."""


@dataclass(frozen=True)
class RecorderConfig:
    """The recorder's parameters, checked by :func:`validate_config`."""

    output: str
    topics: tuple[tuple[str, str | None], ...]   # (topic, type or None: from the graph)
    qos_depth: int = 1000
    reliability: str = 'reliable'
    chunk_size: int = 128 * 1024
    compression: str = 'zstd'
    flush_period: float = 1.0
    discovery_period: float = 0.5
    source_timestamps: bool = True
    max_bag_size: int = 0            # bytes per file, 0 = no split by size
    max_bag_duration: float = 0.0    # s per file, 0 = no split by duration
    batch: int = 256                 # messages queued per write to the file (1 = at once)
    status_period: float = 60.0      # s between "recording: ..." log lines, 0 = none

    @property
    def split(self) -> bool:
        """Whether the recording is split into files (by size or duration)."""
        return self.max_bag_size > 0 or self.max_bag_duration > 0


@dataclass(frozen=True)
class Param:
    """One recorder parameter: its ROS descriptor as data.

    ``kind``: ``str``, ``strings`` (a string array), ``int``, ``float`` or ``bool``;
    ``low``, ``high``: the descriptor's range (None: no range).
    """

    name: str
    kind: str
    description: str
    low: float | None = None
    high: float | None = None


PARAMS = (
    Param('output', 'str',
          'bag path; empty = bags/run_<UTC time>.mcap under the working directory'),
    Param('topics', 'strings', '"/topic:pkg/msg/Type" or "/topic" (type from the graph)'),
    Param('qos_depth', 'int', 'subscription history depth (KEEP_LAST), messages', 1, 1_000_000),
    Param('reliability', 'str', 'reliable | best_effort'),
    Param('chunk_size', 'int', 'uncompressed bytes per MCAP chunk', 4096, 64 * 2**20),
    Param('compression', 'str', 'zstd | lz4 | none'),
    Param('flush_period', 'float',
          'forced chunk flush period, s (0 = never); bounds the loss on SIGKILL', 0.0, 3600.0),
    Param('discovery_period', 'float',
          'graph look-up period for topics given without a type, s', 0.01, 60.0),
    Param('source_timestamps', 'bool',
          'publish_time from the DDS source timestamp (false: = receive time; '
          'required on rclpy EventsExecutor)'),
    Param('max_bag_size', 'int', 'split: bytes per file (rosbag2 max_bag_size), 0 = no limit',
          0, 2**62),
    Param('max_bag_duration', 'float',
          'split: seconds of recording per file (rosbag2 max_bag_duration), 0 = no limit',
          0.0, 1e9),
    Param('batch', 'int',
          'messages queued before one batched write to the file (1 = each at once); the '
          'queue is also written by every flush, counts() and close()', 1, 100_000),
    Param('status_period', 'float',
          's between log lines saying where and how much the recorder has written (0 = none)',
          0.0, 86400.0),
)


def parse_topic(spec: str | tuple[str, str | None]) -> tuple[str, str | None]:
    """``'/t:pkg/msg/T'`` or ``('/t', 'pkg/msg/T')`` or ``'/t'`` -> (topic, type or None)."""
    if isinstance(spec, tuple):
        topic, type_name = spec
    else:
        topic, _, type_name = str(spec).partition(':')
    topic = topic.strip()
    type_name = (type_name or '').strip() or None
    if type_name is not None and type_name.count('/') == 1:  # pkg/Type -> pkg/msg/Type
        pkg, name = type_name.split('/')
        type_name = f'{pkg}/msg/{name}'
    return topic, type_name


def topic_spec(spec: str | tuple[str, str | None]) -> str:
    """A topic as the ``topics`` parameter spells it: ``'/t:pkg/msg/T'`` or ``'/t'``."""
    return spec if isinstance(spec, str) else f'{spec[0]}:{spec[1] or ""}'.rstrip(':')


def validate_config(cfg: RecorderConfig) -> list[str]:
    """Reasons the configuration is refused (empty if valid)."""
    problems = []
    if not cfg.topics:
        problems.append('topics is empty: give at least one "/topic[:pkg/msg/Type]"')
    seen = set()
    for topic, type_name in cfg.topics:
        if not topic.startswith('/') or len(topic) < 2:
            problems.append(f'topic {topic!r} must be an absolute name such as /inverter/command')
        if topic in seen:
            problems.append(f'topic {topic} is listed twice')
        seen.add(topic)
        if type_name is not None and type_name.count('/') != 2:
            problems.append(f'type {type_name!r} of {topic} must be pkg/msg/Type')
    if cfg.qos_depth < 1:
        problems.append(f'qos_depth must be >= 1, got {cfg.qos_depth}')
    if cfg.reliability not in _RELIABILITIES:
        problems.append(f'reliability must be one of {_RELIABILITIES}, got {cfg.reliability!r}')
    if not 4096 <= cfg.chunk_size <= 64 * 2**20:
        problems.append(f'chunk_size must be in [4096, 67108864] bytes, got {cfg.chunk_size}')
    if cfg.compression not in _COMPRESSIONS:
        problems.append(f'compression must be one of {_COMPRESSIONS}, got {cfg.compression!r}')
    if not cfg.flush_period >= 0.0:
        problems.append(f'flush_period must be >= 0 s, got {cfg.flush_period}')
    if not cfg.discovery_period > 0.0:
        problems.append(f'discovery_period must be > 0 s, got {cfg.discovery_period}')
    if cfg.max_bag_size != 0 and cfg.max_bag_size < cfg.chunk_size:
        problems.append(f'max_bag_size must be 0 (no limit) or >= chunk_size '
                        f'({cfg.chunk_size} B), got {cfg.max_bag_size}')
    if not cfg.max_bag_duration >= 0.0:
        problems.append(f'max_bag_duration must be >= 0 s (0 = no limit), '
                        f'got {cfg.max_bag_duration}')
    if not cfg.status_period >= 0.0:
        problems.append(f'status_period must be >= 0 s (0 = none), got {cfg.status_period}')
    if not 1 <= cfg.batch <= 100_000:
        problems.append(f'batch must be in [1, 100000] messages, got {cfg.batch}')
    return problems


def config_from_values(values: dict) -> RecorderConfig:
    """The configuration from the parameters' values (name -> value, every name of
    :data:`PARAMS`); ``topics`` as strings (:func:`parse_topic`).

    Raises
    ------
    RecorderConfigError
        'recorder parameters refused: ' and every reason of :func:`validate_config`;
        also a missing or unknown parameter name.
    """
    names = [p.name for p in PARAMS]
    wrong = sorted(set(names) ^ set(values))
    if wrong:
        raise RecorderConfigError(f'recorder parameters refused: missing or unknown '
                                  f'{", ".join(wrong)}')
    kw = dict(values)
    kw['topics'] = tuple(parse_topic(s) for s in values['topics'])
    cfg = RecorderConfig(**kw)
    problems = validate_config(cfg)
    if problems:
        raise RecorderConfigError('recorder parameters refused: ' + '; '.join(problems))
    return cfg


def default_output(directory: str | Path = 'bags') -> Path:
    """``bags/run_<UTC time>.mcap`` (a free name) under the working directory."""
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime('%Y%m%dT%H%M%SZ')
    base = Path(directory) / f'run_{stamp}.mcap'
    path, i = base, 1
    while path.exists():
        path = base.with_name(f'run_{stamp}_{i}.mcap')
        i += 1
    return path


def bag_path(cfg: RecorderConfig) -> Path:
    """Where the recording goes: ``output`` (or :func:`default_output`); a split recording
    is a directory, rosbag2's layout (``run.mcap`` -> ``run/run_<n>.mcap``)."""
    path = Path(cfg.output) if cfg.output else default_output()
    if cfg.split and path.suffix == '.mcap':
        path = path.with_suffix('')
    return path


def describe(cfg: RecorderConfig, path: Path, file: Path) -> str:
    """The start-up line: how many topics go where (``file``: the first file written)."""
    limits = [f'{cfg.max_bag_size / 1e6:g} MB' if cfg.max_bag_size else '',
              f'{cfg.max_bag_duration:g} s' if cfg.max_bag_duration else '']
    split = (f'; split into {path}/{path.name}_<n>.mcap at '
             + ' or '.join(x for x in limits if x) + ' per file') if cfg.split else ''
    return (f'recording {len(cfg.topics)} topics to {file} (depth {cfg.qos_depth}, '
            f'{cfg.compression} chunks of {cfg.chunk_size} B{split})')
