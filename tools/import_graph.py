"""The import graph of the workspace's Python packages, read from the source (ast).

``python tools/import_graph.py`` prints one line per package: what it imports from the
suite, and which third-party ROS modules (rclpy, rcl_interfaces, ...) it uses. Every import
counts, also those inside functions (lazy imports). ``tests/unit/test_architecture.py``
checks the graph against the rules of docs/architecture.md.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / 'ros_ws' / 'src'
ROS_MODULES = ('rclpy', 'rcl_interfaces', 'builtin_interfaces', 'std_msgs', 'diagnostic_msgs',
               'rosidl_runtime_py', 'inv_interfaces')


def packages() -> dict:
    """Package name -> its module directory, for every ament_python package under src/."""
    out = {}
    for setup in sorted(SRC.glob('*/setup.py')):
        name = setup.parent.name
        if (setup.parent / name).is_dir():
            out[name] = setup.parent / name
    return out


def imports_of(path: Path) -> set:
    """Top-level module names imported anywhere in one file (relative imports excluded)."""
    tree = ast.parse(path.read_text(encoding='utf-8'), filename=str(path))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name.split('.')[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split('.')[0])
    return names


def graph() -> dict:
    """Package -> (suite packages it imports, ROS modules it imports)."""
    pkgs = packages()
    out = {}
    for name, root in pkgs.items():
        found = set()
        for f in root.rglob('*.py'):
            found |= imports_of(f)
        suite = sorted(n for n in found if n in pkgs and n != name)
        ros = sorted(n for n in found if n in ROS_MODULES)
        out[name] = (suite, ros)
    return out


def main() -> int:
    for name, (suite, ros) in graph().items():
        print(f'{name:16} -> {", ".join(suite) or "-":60} ROS: {", ".join(ros) or "none"}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
