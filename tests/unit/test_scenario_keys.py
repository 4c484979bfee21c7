"""A scenario key the loader does not know is an error naming it (it used to be ignored and
the run passed with 0 requests)."""

import pytest

from inv_bringup.scenario import default_scenario_path, load_scenario

_BASE = 'name: t\nsteps: 100\nrequests:\n  - {at_step: 10, p: 500.0, q: 0.0}\n'


@pytest.mark.parametrize('text, named', [
    (_BASE + 'bogus_key: 1\n', "'bogus_key'"),
    (_BASE.replace('requests:', 'request:'), "'request'"),
    ('steps: 100\nrequests:\n  - {at_step: 10, p: 500.0, q: 0.0, dryrun: true}\n', "'dryrun'"),
    (_BASE + 'plant: {r: 0.12, u_maxx: 116.0}\n', "'u_maxx'"),
])
def test_unknown_keys_are_errors_naming_them(tmp_path, text, named):
    f = tmp_path / 's.yaml'
    f.write_text(text)
    with pytest.raises(ValueError) as exc:
        load_scenario(f)
    assert named in str(exc.value), f'the error does not name the unknown key: {exc.value}'


def test_the_shipped_scenarios_and_a_plain_one_load(tmp_path):
    f = tmp_path / 's.yaml'
    f.write_text(_BASE + 'plant: {r: 0.12}\n')
    assert len(load_scenario(f).requests) == 1
    shipped = default_scenario_path()
    for name in ('default.yaml', 'grid_fault.yaml'):
        assert load_scenario(shipped.with_name(name)).requests


def test_scenario_kind_reads_the_top_level_key(tmp_path):
    from inv_bringup.scenario import scenario_kind
    for key in ('fleet_demo', 'feeder_demo'):
        f = tmp_path / f'{key}.yaml'
        f.write_text(f'{key}:\n  steps: 10\n')
        assert scenario_kind(f) == key
    one = tmp_path / 'one.yaml'
    one.write_text('requests: []\n')
    assert scenario_kind(one) == 'suite'
    bad = tmp_path / 'bad.yaml'
    bad.write_text('a: [\n')
    assert scenario_kind(bad) == 'suite'        # its loader says what is wrong
    assert scenario_kind(tmp_path / 'missing.yaml') == 'suite'
