"""Message definitions as rosbag2 (jazzy) writes them into a bag's schemas.

``schema_text`` is the ``ros2msg`` schema data of a type: its ``.msg`` text, then each
dependency once, depth-first, in sorted order of the names as written, each after
``"\n" + "=" * 80 + "\nMSG: pkg/Type\n"`` (``ros2idl`` / ``IDL:`` when there is no .msg, as
rosbag2 does); ``type_hash`` the ``RIHS01_...`` hash from the generated type description.
The files are looked up under the install prefixes (``AMENT_PREFIX_PATH``).
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Sequence


__all__ = ['DefinitionNotFoundError', 'message_definition', 'schema_text', 'search_prefixes',
           'split_type', 'type_hash']

# As in rosbag2_storage_mcap/src/message_definition_cache.cpp.
_PACKAGE_TYPENAME = re.compile(r'^([a-zA-Z][a-zA-Z0-9_]*)/((?:msg|srv)/)?([a-zA-Z][a-zA-Z0-9_]*)$')
_MSG_FIELD_TYPE = re.compile(r'(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+')
_IDL_FIELD_TYPE = re.compile(r'(?:^|\n)#include\s+(?:"|<)([a-zA-Z0-9_/]+)\.idl(?:"|>)')
_PRIMITIVE_TYPES = frozenset({
    'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16', 'uint16',
    'int32', 'uint32', 'int64', 'uint64', 'string'})
_DELIMITER = '=' * 80 + '\n'
_MAX_DEPTH = 50


class DefinitionNotFoundError(LookupError):
    """No ``.msg`` (or ``.idl``) file for a type under any prefix searched."""


def search_prefixes(prefixes: Sequence[str | os.PathLike] | None) -> list[Path]:
    if prefixes is None:
        prefixes = [p for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    return [Path(p) for p in prefixes]


def split_type(name: str) -> tuple[str, str, str]:
    match = _PACKAGE_TYPENAME.match(name)
    if match is None:
        raise ValueError(f'type name {name!r} is not of the form pkg/msg/Type or pkg/Type')
    return match.group(1), (match.group(2) or 'msg/').rstrip('/'), match.group(3)


def _share_file(package: str, relative: str, prefixes: list[Path]) -> Path | None:
    # ament_index: the first prefix that registers the package owns its share/ dir.
    for prefix in prefixes:
        if (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / package).exists():
            candidate = prefix / 'share' / package / relative
            if candidate.is_file():
                return candidate
            break
    for prefix in prefixes:  # unregistered package (e.g. a bare share/ tree)
        candidate = prefix / 'share' / package / relative
        if candidate.is_file():
            return candidate
    return None


def _full_text(root: str, fmt: str, prefixes: list[Path]) -> str:
    ext = '.msg' if fmt == 'msg' else '.idl'
    seen: set[str] = set()
    cache: dict[str, tuple[str, list[str]]] = {}

    def load(name: str) -> tuple[str, list[str]]:
        if name not in cache:
            package, namespace, type_name = split_type(name)
            path = _share_file(package, f'{namespace}/{type_name}{ext}', prefixes)
            if path is None:
                raise DefinitionNotFoundError(
                    f'no {ext} file for {name} under share/{package}/{namespace}/ of any of '
                    f'{[str(p) for p in prefixes]}')
            text = path.read_text(encoding='utf-8')
            if fmt == 'msg':
                deps = set()
                for m in _MSG_FIELD_TYPE.finditer(text):
                    t = m.group(1)
                    if t in _PRIMITIVE_TYPES:
                        continue
                    deps.add(t if '/' in t else f'{package}/{t}')
            else:
                deps = {m.group(1) for m in _IDL_FIELD_TYPE.finditer(text)}
            cache[name] = (text, sorted(deps))  # std::set order
        return cache[name]

    def append(name: str, depth: int) -> str:
        if depth <= 0:
            raise ValueError(f'definition of {root} nests deeper than {_MAX_DEPTH} levels')
        text, deps = load(name)
        parts = [text]
        for dep in deps:
            if dep not in seen:
                seen.add(dep)
                tag = 'MSG: ' if fmt == 'msg' else 'IDL: '
                parts.append('\n' + _DELIMITER + tag + dep + '\n')
                parts.append(append(dep, depth - 1))
        return ''.join(parts)

    result = append(root, _MAX_DEPTH)
    if fmt == 'idl':
        result = _DELIMITER + 'IDL: ' + root + '\n' + result
    return result


def schema_text(type_name: str, *, prefixes: Sequence[str | os.PathLike] | None = None) -> str:
    """The ``ros2msg`` schema text of a message type, as rosbag2_storage_mcap builds it.

    Parameters
    ----------
    type_name : str
        ``pkg/msg/Type`` (or ``pkg/Type``).
    prefixes : sequence of path, optional
        Install prefixes searched for ``share/<pkg>/msg/<Type>.msg``; default
        ``AMENT_PREFIX_PATH``.

    Raises
    ------
    DefinitionNotFoundError
        A ``.msg`` of the type or of one of its dependencies is missing.
    """
    return _full_text(type_name, 'msg', search_prefixes(prefixes))


def message_definition(type_name: str, *,
                       prefixes: Sequence[str | os.PathLike] | None = None) -> tuple[str, str]:
    """(schema encoding, schema text) as rosbag2 stores it: ``ros2msg``, else ``ros2idl``.

    Returns ``('', '')`` when neither definition exists (rosbag2 then leaves it empty).
    """
    paths = search_prefixes(prefixes)
    try:
        return 'ros2msg', _full_text(type_name, 'msg', paths)
    except DefinitionNotFoundError:
        pass
    try:
        return 'ros2idl', _full_text(type_name, 'idl', paths)
    except DefinitionNotFoundError:
        return '', ''


def type_hash(type_name: str, *, prefixes: Sequence[str | os.PathLike] | None = None) -> str:
    """``RIHS01_<hex>`` of a type from its generated ``.json`` type description, or ``''``."""
    try:
        package, namespace, short = split_type(type_name)
    except ValueError:
        return ''
    path = _share_file(package, f'{namespace}/{short}.json', search_prefixes(prefixes))
    if path is None:
        return ''
    import json
    try:
        hashes = json.loads(path.read_text(encoding='utf-8')).get('type_hashes', [])
    except (OSError, ValueError):
        return ''
    full = f'{package}/{namespace}/{short}'
    for entry in hashes:
        if entry.get('type_name') == full:
            return str(entry.get('hash_string', ''))
    return ''
