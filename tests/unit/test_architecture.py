"""The package graph has the shape docs/architecture.md describes (read from the source).

Every import counts, also lazy ones inside functions (``tools/import_graph.py``).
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
    'inv_sim': {'inv_core', 'inv_ros', 'inv_auth'},
    'inv_controller': {'inv_core', 'inv_certificate', 'inv_ros', 'inv_auth'},
    'inv_admission': {'inv_core', 'inv_certificate', 'inv_ros', 'inv_auth'},
    'inv_fleet': {'inv_core', 'inv_certificate', 'inv_ros', 'inv_auth', 'inv_feeder'},
    'inv_view': {'inv_core', 'inv_certificate', 'inv_ros', 'inv_bag'},
    'inv_feeder': set(),
    'inv_grid': {'inv_core', 'inv_ros', 'inv_feeder'},
}
#: Packages with a node of their own: none of them imports another.
NODE_PACKAGES = {'inv_sim', 'inv_controller', 'inv_admission', 'inv_fleet', 'inv_view', 'inv_grid'}
#: Packages that must not touch ROS at all (pure Python + numpy/scipy/cvxpy/cryptography).
ROS_FREE = {'inv_core', 'inv_certificate', 'inv_auth', 'inv_analysis', 'inv_feeder'}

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
        assert not set(suite) & NODE_PACKAGES, f'{pkg} imports {sorted(set(suite) & NODE_PACKAGES)}'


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
