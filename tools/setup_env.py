#!/usr/bin/env python3
"""Idempotent set-up of the project environment (called by ./run).

Steps, each skipped when its inputs did not change:

1. ``.venv/``: a virtualenv of the running interpreter with the exact lock
   ``requirements.txt`` installed; the ROS wheels' CMake files rewritten from
   the wheel build machine's interpreter paths to this one's.
2. ``ros_ws/install/``: the colcon workspace (merge install), rebuilding only
   the packages whose files changed (or all of them after a venv change).
3. ``.setup/env.sh``: the environment script (PATH, PYTHONPATH,
   LD_LIBRARY_PATH, AMENT_PREFIX_PATH, CMAKE_PREFIX_PATH).

Progress: one line per step and per package built, each with its time; the
tools' own output goes to ``.setup/pip-install.log`` and
``.setup/colcon-build.log`` (its tail and the path are printed on failure);
a long silent stretch gets one "still ..." line every 15 s.

A step's stamp is written only after the step succeeded, so a failed or
interrupted run is redone next time. Uses only the standard library: it runs
before the venv exists.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
VENV = ROOT / '.venv'
WS = ROOT / 'ros_ws'
SETUP_DIR = ROOT / '.setup'
REQUIREMENTS = ROOT / 'requirements.txt'
VENV_STAMP = VENV / '.inv-requirements.sha256'
BUILD_STAMP = WS / 'install' / '.inv-build.json'
ENV_SCRIPT = SETUP_DIR / 'env.sh'
PIP_LOG = SETUP_DIR / 'pip-install.log'

# The wheels were built in a manylinux image with this interpreter prefix.
_WHEEL_PY_PREFIX = re.compile(r'/opt/python/cp3\d+-cp3\d+')


class SetupError(RuntimeError):
    """A set-up step failed; the message says which and what to do."""


def log(msg: str) -> None:
    print(f'[setup] {msg}', file=sys.stderr, flush=True)


def _sha256(*chunks: bytes) -> str:
    h = hashlib.sha256()
    for c in chunks:
        h.update(c)
        h.update(b'\0')
    return h.hexdigest()


def venv_python() -> Path:
    return VENV / 'bin' / 'python'


def _py_tag() -> str:
    return f'{sys.version_info[0]}.{sys.version_info[1]}'


def _venv_works() -> bool:
    py = venv_python()
    if not py.exists():
        return False
    r = subprocess.run([str(py), '-c', 'import sys; print(sys.version_info[:2])'],
                       capture_output=True, text=True)
    return r.returncode == 0 and r.stdout.strip() == str(sys.version_info[:2])


def _run(cmd: list[str], what: str, **kw) -> None:
    r = subprocess.run(cmd, capture_output=True, text=True, errors='replace', **kw)
    if r.returncode != 0:
        print((r.stdout + r.stderr)[-3000:], file=sys.stderr)
        raise SetupError(f'{what} failed (exit {r.returncode}): {" ".join(cmd)}')


def _stream(cmd: list[str], log_file: Path, on_line, *, busy, env=None, cwd=None,
            every: float = 15.0) -> int:
    """Run ``cmd`` with all of its output to ``log_file``; ``on_line(line)`` sees each
    line; when nothing was reported for ``every`` s, one line ``busy()`` says what is
    still going on. The exit status."""
    import threading
    log_file.parent.mkdir(parents=True, exist_ok=True)
    state = {'last': time.monotonic(), 'done': False}
    t0 = time.monotonic()

    def heartbeat():
        while not state['done']:
            time.sleep(1.0)
            if not state['done'] and time.monotonic() - state['last'] >= every:
                log(f'  ... {time.monotonic() - t0:.0f} s: {busy()}')
                state['last'] = time.monotonic()
    with open(log_file, 'w') as out:
        proc = subprocess.Popen(cmd, env=env, cwd=cwd, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True, errors='replace')
        th = threading.Thread(target=heartbeat, daemon=True)
        th.start()
        try:
            for line in proc.stdout:
                out.write(line)
                if on_line(line):
                    state['last'] = time.monotonic()
            return proc.wait()
        finally:
            state['done'] = True


class PipPhase:
    """What ``pip install -r`` is doing, from its output lines (for the progress line).

    pip resolves (``Collecting``, ``Requirement already satisfied``), downloads
    (``Downloading``), builds wheels (``Building wheel for``), then installs
    (``Installing collected packages: ...``) and prints nothing more until it is done.
    """

    def __init__(self, n_req: int) -> None:
        self.n_req = n_req
        self.resolved = 0
        self.downloaded = 0
        self.last_download = ''
        self.building = ''
        self.installing = 0

    def see(self, line: str) -> None:
        s = line.strip()
        if s.startswith(('Collecting ', 'Requirement already satisfied')):
            self.resolved += 1
        elif s.startswith('Downloading '):
            self.downloaded += 1
            self.last_download = s.split()[1].rsplit('/', 1)[-1]
        elif s.startswith('Building wheel for '):
            self.building = s.split()[3]
        elif s.startswith('Installing collected packages:'):
            self.installing = len([n for n in s.split(':', 1)[1].split(',') if n.strip()])

    def busy(self) -> str:
        if self.installing:
            return (f'pip: installing {self.installing} package(s) (all {self.resolved} '
                    'resolved; pip prints nothing until the install is done)')
        if self.building:
            return f'pip: building a wheel for {self.building}'
        if self.resolved >= self.n_req and self.downloaded:
            return (f'pip: all {self.resolved} packages resolved, {self.downloaded} '
                    f'downloaded (last {self.last_download}); installing comes next')
        if self.resolved >= self.n_req:
            return (f'pip: all {self.resolved} packages resolved; downloading or preparing '
                    'the install')
        return (f'pip: {self.resolved} of about {self.n_req} packages resolved'
                + (f', {self.downloaded} downloaded' if self.downloaded else ''))


def ensure_venv() -> bool:
    """Create/refresh the venv. Returns True if anything was (re)installed."""
    want = _sha256(REQUIREMENTS.read_bytes(), _py_tag().encode(), sys.executable.encode())
    if _venv_works() and VENV_STAMP.exists() and VENV_STAMP.read_text().strip() == want:
        return False
    t0 = time.monotonic()
    if not _venv_works():
        if VENV.exists():
            log(f'removing unusable {VENV}')
            shutil.rmtree(VENV)
        _run([sys.executable, '-m', 'venv', str(VENV)], 'create virtualenv')
        log(f'1/3 virtualenv created ({time.monotonic() - t0:.0f} s)')
    VENV_STAMP.unlink(missing_ok=True)
    t1 = time.monotonic()
    n_req = sum(1 for ln in REQUIREMENTS.read_text().splitlines()
                if ln.strip() and not ln.lstrip().startswith(('#', '-')) and '==' in ln)
    log(f'1/3 pip install of {n_req} pinned packages (requirements.txt; full output: '
        f'{PIP_LOG.relative_to(ROOT)})')
    seen = {'n': 0, 'installed': ''}
    phase = PipPhase(n_req)

    def on_pip(line: str) -> bool:
        phase.see(line)
        if line.startswith('Successfully installed'):
            seen['installed'] = line
        return False
    rc = _stream([str(venv_python()), '-m', 'pip', 'install', '--disable-pip-version-check',
                  '--no-input', '--progress-bar', 'off', '-r', str(REQUIREMENTS)], PIP_LOG,
                 on_pip, busy=phase.busy)
    if rc != 0:
        tail = PIP_LOG.read_text(errors='replace').splitlines()[-25:]
        print('\n'.join(tail), file=sys.stderr)
        raise SetupError(f'pip install -r requirements.txt failed (exit {rc}); its full '
                         f'output is in {PIP_LOG}')
    n_inst = len(seen['installed'].split()) - 2 if seen['installed'] else 0
    n = rewrite_wheel_paths()
    VENV_STAMP.write_text(want + '\n')
    log(f'1/3 virtualenv ready: {n_inst} package(s) installed, interpreter paths rewritten '
        f'in {n} CMake file(s) ({time.monotonic() - t1:.0f} s)')
    return True


def _venv_paths() -> tuple[str, str]:
    r = subprocess.run(
        [str(venv_python()), '-c',
         'import sysconfig, numpy; print(sysconfig.get_paths()["include"]); '
         'print(numpy.get_include())'],
        capture_output=True, text=True)
    if r.returncode != 0:
        raise SetupError(f'cannot query the venv interpreter: {r.stderr.strip()}')
    include, numpy_include = r.stdout.split()
    return include, numpy_include


def rewrite_wheel_paths() -> int:
    """Rewrite ``/opt/python/cp3XX-cp3XX/...`` in the venv's CMake files.

    The include dir of the wheel build interpreter becomes this interpreter's,
    and the numpy include under it the venv's numpy include. Idempotent:
    a rewritten file has no such path left. Returns the number of files changed.
    """
    include, numpy_include = _venv_paths()
    pattern_numpy = re.compile(_WHEEL_PY_PREFIX.pattern
                               + r'/lib/python3\.\d+/site-packages/numpy/(?:_?core/)?include')
    pattern_include = re.compile(_WHEEL_PY_PREFIX.pattern + r'/include/python3\.\d+')
    changed = 0
    for base in (VENV / 'share', VENV / 'lib' / 'cmake'):
        if not base.is_dir():
            continue
        for path in base.rglob('*.cmake'):
            text = path.read_text(errors='surrogateescape')
            if '/opt/python/' not in text:
                continue
            new = pattern_numpy.sub(numpy_include, text)
            new = pattern_include.sub(include, new)
            if new != text:
                path.write_text(new, errors='surrogateescape')
                changed += 1
    return changed


def _packages() -> dict[str, Path]:
    pkgs = {}
    for xml in sorted((WS / 'src').glob('*/package.xml')):
        m = re.search(r'<name>\s*([^<\s]+)\s*</name>', xml.read_text())
        if m:
            pkgs[m.group(1)] = xml.parent
    return pkgs


def _tree_hash(path: Path) -> str:
    h = hashlib.sha256()
    for f in sorted(path.rglob('*')):
        if not f.is_file() or '__pycache__' in f.parts or f.suffix == '.pyc' \
                or any(p.endswith('.egg-info') for p in f.parts):
            continue
        h.update(str(f.relative_to(path)).encode())
        h.update(b'\0')
        h.update(f.read_bytes())
        h.update(b'\0')
    return h.hexdigest()


def base_env() -> dict[str, str]:
    """Environment with the venv (and the workspace install, if any) on the paths."""
    env = dict(os.environ)
    v, inst = str(VENV), str(WS / 'install')
    pyver = f'python{_py_tag()}'
    env['VIRTUAL_ENV'] = v
    env['PATH'] = os.pathsep.join([f'{v}/bin', env.get('PATH', '')])
    env['AMENT_PREFIX_PATH'] = os.pathsep.join([inst, v])
    env['CMAKE_PREFIX_PATH'] = os.pathsep.join([inst, v])
    env['LD_LIBRARY_PATH'] = os.pathsep.join(
        [f'{inst}/lib', f'{v}/lib'] + ([env['LD_LIBRARY_PATH']] if env.get('LD_LIBRARY_PATH') else []))
    env['PYTHONPATH'] = os.pathsep.join(
        [f'{inst}/lib/{pyver}/site-packages']
        + ([env['PYTHONPATH']] if env.get('PYTHONPATH') else []))
    env.pop('PYTHONHOME', None)
    return env


def _drop_installed_modules(names) -> None:
    """Remove the installed Python modules of the ament_python packages about to be rebuilt.

    colcon installs by copying and never deletes: a module removed or renamed in the source
    would stay importable from ``install/`` and hide a missing import from the tests.
    """
    site = WS / 'install' / 'lib' / f'python{_py_tag()}' / 'site-packages'
    for name in names:
        shutil.rmtree(site / name, ignore_errors=True)
        for egg in site.glob(f'{name}-*.egg-info'):
            shutil.rmtree(egg, ignore_errors=True)


def ensure_workspace(venv_changed: bool) -> None:
    pkgs = _packages()
    if not pkgs:
        raise SetupError(f'no packages under {WS / "src"}')
    venv_id = VENV_STAMP.read_text().strip()
    want = {name: _sha256(_tree_hash(p).encode(), venv_id.encode()) for name, p in pkgs.items()}
    have = {}
    if BUILD_STAMP.exists() and not venv_changed:
        try:
            have = json.loads(BUILD_STAMP.read_text())
        except (OSError, ValueError):
            have = {}
    todo = sorted(n for n in pkgs if have.get(n) != want[n])
    if not todo:
        return
    t0 = time.monotonic()
    log(f'2/3 colcon build of {len(todo)} package(s): {" ".join(todo)} (full output: '
        f'{(SETUP_DIR / "colcon-build.log").relative_to(ROOT)})')
    # Drop the stamps of what we rebuild first: an interrupted build is redone.
    keep = {n: h for n, h in have.items() if n in pkgs and n not in todo}
    BUILD_STAMP.parent.mkdir(parents=True, exist_ok=True)
    BUILD_STAMP.write_text(json.dumps(keep, indent=1, sort_keys=True))
    _drop_installed_modules([n for n in todo if (pkgs[n] / 'setup.py').exists()])
    env = base_env()
    cmd = [str(VENV / 'bin' / 'colcon'), '--log-base', str(WS / 'log'), 'build',
           '--merge-install', '--base-paths', str(WS / 'src'),
           '--build-base', str(WS / 'build'), '--install-base', str(WS / 'install'),
           '--event-handlers', 'console_direct-', 'console_stderr-', 'console_cohesion-',
           'console_start_end+', 'summary+',
           '--cmake-args', f'-DPython3_EXECUTABLE={venv_python()}', '-DBUILD_TESTING=OFF',
           '--packages-select', *todo]
    log_file = SETUP_DIR / 'colcon-build.log'
    building: dict = {}

    def on_colcon(line: str) -> bool:
        # everything to the log; one line per package finished (with its time) to the terminal
        if line.startswith('Starting >>> '):
            building[line.split()[2]] = time.monotonic()
        elif line.startswith(('Finished <<< ', 'Failed ')):
            name = line.split()[2]
            building.pop(name, None)
            log('  ' + line.rstrip())
            return True
        return False
    rc = _stream(cmd, log_file, on_colcon, env=env, cwd=str(WS),
                 busy=lambda: 'still building ' + (', '.join(
                     f'{n} ({time.monotonic() - t:.0f} s)' for n, t in building.items())
                     or 'the workspace'))
    r = subprocess.CompletedProcess(cmd, rc)
    if r.returncode != 0:
        tail = log_file.read_text(errors='replace').splitlines()[-60:]
        print('\n'.join(tail), file=sys.stderr)
        raise SetupError(f'colcon build failed (exit {r.returncode}); the packages\' own '
                         f'output is in {WS / "log" / "latest_build"}')
    keep.update({n: want[n] for n in todo})
    BUILD_STAMP.write_text(json.dumps(keep, indent=1, sort_keys=True))
    log(f'2/3 workspace built ({time.monotonic() - t0:.0f} s)')


def write_env_script() -> None:
    env = base_env()
    lines = ['# Generated by tools/setup_env.py: source it to use the project environment.']
    for key in ('VIRTUAL_ENV', 'AMENT_PREFIX_PATH', 'CMAKE_PREFIX_PATH'):
        lines.append(f'export {key}="{env[key]}"')
    v, inst = str(VENV), str(WS / 'install')
    pyver = f'python{_py_tag()}'
    lines += [
        f'export PATH="{v}/bin${{PATH:+:$PATH}}"',
        f'export LD_LIBRARY_PATH="{inst}/lib:{v}/lib${{LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}}"',
        f'export PYTHONPATH="{inst}/lib/{pyver}/site-packages${{PYTHONPATH:+:$PYTHONPATH}}"',
        'unset PYTHONHOME',
    ]
    text = '\n'.join(lines) + '\n'
    SETUP_DIR.mkdir(exist_ok=True)
    if not ENV_SCRIPT.exists() or ENV_SCRIPT.read_text() != text:
        ENV_SCRIPT.write_text(text)
        log(f'3/3 environment script written: {ENV_SCRIPT.relative_to(ROOT)}')


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--rewrite-only', action='store_true',
                    help='only rewrite the wheel interpreter paths in the venv')
    args = ap.parse_args(argv)
    if sys.version_info[:2] not in ((3, 11), (3, 12)):
        print(f'error: Python 3.11 or 3.12 is required, this is {sys.version.split()[0]}: '
              'install python3.11 or python3.12 (or set PYTHON=/path/to/python3.1x)',
              file=sys.stderr)
        return 2
    try:
        if args.rewrite_only:
            log(f'rewrote interpreter paths in {rewrite_wheel_paths()} CMake file(s)')
            return 0
        changed = ensure_venv()
        ensure_workspace(changed)
        write_env_script()
    except SetupError as exc:
        print(f'error: set-up: {exc}', file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print('error: set-up interrupted; the next ./run redoes the unfinished step',
              file=sys.stderr)
        return 130
    return 0


if __name__ == '__main__':
    sys.exit(main())
