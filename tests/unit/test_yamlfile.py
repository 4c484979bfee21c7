"""inv_core.yamlfile.read_yaml: one line naming the file and what is wrong."""

import pytest

from inv_core.yamlfile import read_yaml


class Bad(ValueError):
    pass


def test_reads_and_refuses_in_one_line(tmp_path):
    good = tmp_path / 'good.yaml'
    good.write_text('a: 1\n')
    assert read_yaml(good) == {'a': 1}
    with pytest.raises(Bad, match=r'^.*missing\.yaml: cannot read: No such file'):
        read_yaml(tmp_path / 'missing.yaml', Bad)
    broken = tmp_path / 'broken.yaml'
    broken.write_text('a: [1,\nb: 2\n')
    with pytest.raises(Bad, match=r'^fleet file: not valid YAML at line \d+: ') as ei:
        read_yaml(broken, Bad, 'fleet file')
    assert '\n' not in str(ei.value)
    latin = tmp_path / 'latin.yaml'
    latin.write_bytes(b'a: \xff\n')
    with pytest.raises(Bad, match='cannot read'):
        read_yaml(latin, Bad)
