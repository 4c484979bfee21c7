"""The import graph of the workspace's Python packages, read from the source (ast).

``python tools/import_graph.py`` prints one line per package: what it imports from the
suite, and which third-party ROS modules (rclpy, rcl_interfaces, ...) it uses; then every
import circle between modules (:func:`import_circles`) and every file name that two packages
use (:func:`file_name_clashes`). Every import counts, also those inside functions (lazy
imports); nothing is imported. ``tests/unit/test_architecture.py`` checks the graph against
the rules of docs/architecture.md.
"""

from __future__ import annotations

import ast
import sys
from collections import defaultdict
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


def modules() -> dict:
    """Dotted module name -> its file, for every module of every package
    (``pkg/__init__.py`` is ``pkg``; ``pkg/sub/__init__.py`` is ``pkg.sub``)."""
    out = {}
    for name, root in packages().items():
        for f in sorted(root.rglob('*.py')):
            parts = (name, *f.relative_to(root).with_suffix('').parts)
            if parts[-1] == '__init__':
                parts = parts[:-1]
            out['.'.join(parts)] = f
    return out


def module_imports(name: str, path: Path, known) -> dict:
    """Suite modules (of ``known``) that module ``name`` (file ``path``) imports ->
    [(line, inside a function)] of each import, relative imports resolved.

    ``from a.b import c`` counts as importing ``a.b.c`` when that is a module, else ``a.b``.
    An import of the module's own package root (``pkg`` from ``pkg.mod``) is left out: Python
    runs a package's ``__init__`` before any of its modules, so every module of a package
    with re-exports would otherwise be in a circle with it.
    """
    tree = ast.parse(path.read_text(encoding='utf-8'), filename=str(path))
    package = name if path.name == '__init__.py' else name.rpartition('.')[0]
    in_function = set()
    for fn in ast.walk(tree):
        if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            in_function.update(id(n) for n in ast.walk(fn) if n is not fn)
    found: dict = defaultdict(list)
    for node in ast.walk(tree):
        targets = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ''
            if node.level:
                up = package.split('.')[:len(package.split('.')) - node.level + 1]
                base = '.'.join(up + ([base] if base else []))
            targets = [f'{base}.{a.name}' if f'{base}.{a.name}' in known else base
                       for a in node.names]
        hit = set()
        for t in targets:
            while t and t not in known:          # import a.b.c of a module a.b: a.b
                t = t.rpartition('.')[0]
            if t and t != name and t != name.split('.')[0]:
                hit.add(t)
        for t in sorted(hit):
            found[t].append((node.lineno, id(node) in in_function))
    return dict(found)


def module_graph() -> dict:
    """Module -> {imported suite module: [(line, inside a function)]}, every module."""
    mods = modules()
    return {name: module_imports(name, path, mods) for name, path in mods.items()}


def _components(edges: dict) -> list:
    """The strongly connected components of more than one module (Tarjan, iterative)."""
    index, low, on, stack, out = {}, {}, set(), [], []
    counter = 0
    for root in sorted(edges):
        if root in index:
            continue
        work = [(root, iter(sorted(edges.get(root, ()))))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(edges.get(w, ())))))
                elif w in on:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
    return sorted(out)


def import_circles(graph: dict | None = None) -> list:
    """Every import circle between modules: a list of groups, each the sorted modules that
    import each other (directly or around), with the imports that close it:
    ``(modules, [(importer, imported, [(line, inside a function)])])``."""
    graph = module_graph() if graph is None else graph
    out = []
    for comp in _components({m: set(t) for m, t in graph.items()}):
        members = set(comp)
        links = [(a, b, sorted(where)) for a in comp for b, where in sorted(graph[a].items())
                 if b in members]
        out.append((comp, links))
    return out


def describe_circle(circle, files: dict | None = None) -> str:
    """One circle as text: its modules, then each import that closes it, with file:line."""
    comp, links = circle
    files = modules() if files is None else files
    lines = [' <-> '.join(comp) + ':']
    for a, b, where in links:
        path = files[a].relative_to(SRC.parent.parent) if a in files else a
        at = ', '.join(f'{line}{" (in a function)" if lazy else ""}' for line, lazy in where)
        lines.append(f'    {a} imports {b}: {path} line {at}')
    return '\n'.join(lines)


def file_name_clashes() -> dict:
    """File name -> the packages that each have a file of that name (``__init__.py`` and
    ``setup.py`` aside): a reader meeting ``audit.py`` should not have to ask which."""
    where = defaultdict(set)
    for name, root in packages().items():
        for f in root.rglob('*.py'):
            if f.name not in ('__init__.py', 'setup.py'):
                where[f.name].add(name)
    return {n: sorted(p) for n, p in sorted(where.items()) if len(p) > 1}


def unexplained_lazy_imports() -> list:
    """``(file, line, import)`` of every import of a suite module inside a function that does
    not say why in a comment (on its line, or on the comment lines right above it and the
    imports it stands with): a suite import belongs at the top of its file unless loading it
    on demand breaks a real dependency (an optional or a heavy one), and then it says so."""
    pkgs = set(packages())
    out = []
    for name, path in modules().items():
        lines = path.read_text(encoding='utf-8').splitlines()
        tree = ast.parse('\n'.join(lines), filename=str(path))
        for fn in ast.walk(tree):
            if not isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            for node in ast.walk(fn):
                if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    mod = node.module
                elif isinstance(node, ast.Import):
                    mod = node.names[0].name
                else:
                    continue
                if mod.split('.')[0] not in pkgs:
                    continue
                if any('#' in ln for ln in lines[node.lineno - 1:node.end_lineno]):
                    continue
                j, said = node.lineno - 2, False
                while j >= 0 and lines[j].strip().startswith(('#', 'from ', 'import ', ')')):
                    if lines[j].strip().startswith('#'):
                        said = True
                        break
                    j -= 1
                if not said:
                    out.append((str(path.relative_to(SRC)), node.lineno,
                                lines[node.lineno - 1].strip()))
    return sorted(set(out))


def main() -> int:
    for name, (suite, ros) in graph().items():
        print(f'{name:16} -> {", ".join(suite) or "-":60} ROS: {", ".join(ros) or "none"}')
    circles = import_circles()
    for c in circles:
        print('import circle: ' + describe_circle(c))
    clashes = file_name_clashes()
    for n, pkgs in clashes.items():
        print(f'file name {n} in {", ".join(pkgs)}')
    print(f'{len(circles)} import circles, {len(clashes)} file names in two packages')
    return 0


if __name__ == '__main__':
    sys.exit(main())
