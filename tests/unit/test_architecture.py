"""The package graph has the shape docs/architecture.md describes (read from the source).

Every import counts, also lazy ones inside functions (``tools/import_graph.py``, which parses
the source with ast and imports none of it).
"""

from __future__ import annotations

import ast
import importlib.util
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
_spec = importlib.util.spec_from_file_location('import_graph', ROOT / 'tools' / 'import_graph.py')
ig = importlib.util.module_from_spec(_spec)
sys.modules['import_graph'] = ig
_spec.loader.exec_module(ig)

#: What each package may import from the suite (docs/architecture.md, "Packages").
ALLOWED = {
    'inv_core': set(),
    'inv_certificate': {'inv_core'},
    'inv_auth': {'inv_core'},
    'inv_ros': {'inv_core', 'inv_certificate', 'inv_auth'},
    'inv_bag': {'inv_core', 'inv_certificate', 'inv_ros', 'inv_auth'},
    'inv_analysis': {'inv_core', 'inv_certificate', 'inv_bag'},
    'inv_identify': {'inv_core', 'inv_certificate', 'inv_bag'},
    'inv_sim': {'inv_core', 'inv_ros', 'inv_auth'},
    'inv_control': {'inv_core', 'inv_certificate', 'inv_auth'},
    'inv_controller': {'inv_core', 'inv_control', 'inv_ros', 'inv_auth'},
    'inv_admission': {'inv_core', 'inv_certificate', 'inv_ros', 'inv_auth', 'inv_identify'},
    'inv_fleet': {'inv_core', 'inv_certificate', 'inv_ros', 'inv_auth', 'inv_feeder'},
    'inv_view': {'inv_core', 'inv_certificate', 'inv_ros', 'inv_bag'},
    'inv_sunspec': {'inv_core'},
    'inv_device': {'inv_core', 'inv_sunspec'},
    'inv_driver': {'inv_core', 'inv_certificate', 'inv_ros', 'inv_auth', 'inv_sunspec',
                   'inv_control'},
    'inv_feeder': {'inv_core'},
    'inv_grid': {'inv_core', 'inv_ros', 'inv_feeder'},
}
#: Packages with a node of their own: none of them imports another.
NODE_PACKAGES = {'inv_sim', 'inv_controller', 'inv_admission', 'inv_fleet', 'inv_view',
                 'inv_driver', 'inv_grid'}
#: Packages that must not touch ROS at all (pure Python + numpy/scipy/cvxpy/cryptography).
ROS_FREE = {'inv_core', 'inv_certificate', 'inv_auth', 'inv_control', 'inv_analysis',
            'inv_sunspec', 'inv_device', 'inv_identify',
            'inv_feeder'}

GRAPH = ig.graph()


def test_every_package_is_known():
    """A new package must be placed in the architecture (ALLOWED) before it lands."""
    assert set(GRAPH) - {'inv_bringup'} == set(ALLOWED), (
        'packages under ros_ws/src and docs/architecture.md disagree: '
        f'{sorted(set(GRAPH) ^ (set(ALLOWED) | {"inv_bringup"}))}')


@pytest.mark.parametrize('pkg', sorted(ALLOWED))
def test_imports_only_what_it_may(pkg):
    suite, _ = GRAPH[pkg]
    extra = sorted(set(suite) - ALLOWED[pkg])
    assert not extra, f'{pkg} imports {extra}; it may import only {sorted(ALLOWED[pkg])}'


def test_no_node_package_imports_another():
    for pkg in NODE_PACKAGES:
        suite, _ = GRAPH[pkg]
        bad = set(suite) & NODE_PACKAGES
        assert not bad, f'{pkg} imports {sorted(bad)}'


def test_nothing_imports_bringup():
    for pkg, (suite, _) in GRAPH.items():
        assert 'inv_bringup' not in suite or pkg == 'inv_bringup', pkg


@pytest.mark.parametrize('pkg', sorted(ROS_FREE))
def test_model_and_certificate_are_ros_free(pkg):
    _, ros = GRAPH[pkg]
    assert not ros, f'{pkg} imports ROS modules {ros}'


def test_the_checker_sees_lazy_imports(tmp_path):
    """The graph would be worthless if an import inside a function escaped it."""
    f = tmp_path / 'm.py'
    f.write_text('def f():\n    import rclpy\n    from inv_admission.x import y\n')
    assert ig.imports_of(f) == {'rclpy', 'inv_admission'}


@pytest.mark.parametrize('pkg', sorted(set(ALLOWED) | {'inv_bringup'}))
def test_each_package_says_what_it_owns_and_may_import(pkg):
    init = ig.packages()[pkg] / '__init__.py'
    doc = ast.get_docstring(ast.parse(init.read_text(encoding='utf-8'))) or ''
    assert len(doc.split()) >= 15, f'{init}: the module docstring should say what {pkg} owns'
    assert 'import' in doc, f'{init}: the module docstring should say what {pkg} may import'


def test_no_import_circle_between_modules():
    """No two modules of a package import each other, directly or around, counting imports
    inside functions: a lazy import that hides a circle is still the circle (behaviour that
    lives outside its owner)."""
    circles = ig.import_circles()
    files = ig.modules()
    if circles:
        pytest.fail(f'{len(circles)} import circle(s) between modules (every import counts, '
                    'also inside functions):\n'
                    + '\n'.join(ig.describe_circle(c, files) for c in circles), pytrace=False)


def test_the_circle_check_sees_a_circle_closed_inside_a_function(tmp_path, monkeypatch):
    """A circle closed only by an import inside a function is found, with its line; a
    package root's re-export of its own modules is not a circle."""
    pkg = tmp_path / 'ros_ws' / 'src' / 'inv_x'
    (pkg / 'inv_x').mkdir(parents=True)
    (pkg / 'setup.py').write_text('')
    (pkg / 'inv_x' / '__init__.py').write_text('from inv_x.a import f\n')
    (pkg / 'inv_x' / 'a.py').write_text('from inv_x import b\n\ndef f():\n    return b.g()\n')
    (pkg / 'inv_x' / 'b.py').write_text('def g():\n    from .a import f\n    return f\n')
    (pkg / 'inv_x' / 'c.py').write_text('import inv_x.a\n')
    monkeypatch.setattr(ig, 'SRC', tmp_path / 'ros_ws' / 'src')
    circles = ig.import_circles()
    assert [c[0] for c in circles] == [['inv_x.a', 'inv_x.b']], circles
    text = ig.describe_circle(circles[0])
    assert 'inv_x.b imports inv_x.a: ros_ws/src/inv_x/inv_x/b.py line 2 (in a function)' in text, \
        text
    assert 'inv_x.a imports inv_x.b: ros_ws/src/inv_x/inv_x/a.py line 1' in text, text


def test_no_file_name_in_two_packages():
    """``audit.py`` in two packages makes a reader ask which one: every file name other than
    ``__init__.py`` and ``setup.py`` belongs to one package."""
    clashes = ig.file_name_clashes()
    if clashes:
        pytest.fail('file names used by more than one package: ' + '; '.join(
            f'{name} in {", ".join(pkgs)}' for name, pkgs in clashes.items()), pytrace=False)


def test_the_file_name_check_sees_a_clash(tmp_path, monkeypatch):
    for pkg in ('inv_x', 'inv_y'):
        d = tmp_path / pkg / pkg
        d.mkdir(parents=True)
        (tmp_path / pkg / 'setup.py').write_text('')
        for f in ('__init__.py', 'audit.py', f'{pkg}_only.py'):
            (d / f).write_text('')
    monkeypatch.setattr(ig, 'SRC', tmp_path)
    assert ig.file_name_clashes() == {'audit.py': ['inv_x', 'inv_y']}


def test_every_lazy_suite_import_says_why():
    """A suite import inside a function only where it breaks a real dependency (an optional
    or a heavy one loaded on demand), with the reason in a comment (docs/architecture.md)."""
    bad = ig.unexplained_lazy_imports()
    assert not bad, ('suite imports inside functions without a reason (move them to the top, '
                     'or say in a comment why they load on demand):\n'
                     + '\n'.join(f'  {f}:{n}: {text}' for f, n, text in bad))


def test_the_lazy_import_check_sees_one_without_a_reason(tmp_path, monkeypatch):
    pkg = tmp_path / 'inv_demo'
    (pkg / 'inv_demo').mkdir(parents=True)
    (pkg / 'setup.py').write_text('')
    (pkg / 'inv_demo' / '__init__.py').write_text('')
    (pkg / 'inv_demo' / 'a.py').write_text(
        'def f():\n    from inv_demo import b\n    return b\n\n\n'
        'def g():\n    # on demand: heavy\n    from inv_demo import b\n    return b\n')
    (pkg / 'inv_demo' / 'b.py').write_text('')
    monkeypatch.setattr(ig, 'SRC', tmp_path)
    assert ig.unexplained_lazy_imports() == [('inv_demo/inv_demo/a.py', 2, 'from inv_demo import b')]
