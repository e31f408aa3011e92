"""The package's shape: ROS-free layers, no import cycles, no private names across modules.

These read the source (``ast``), so they fail on the commit that breaks a rule, with the
module and line that did.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / 'drill_twin'
#: layers that must run without ROS (the maths, the files, the analysis)
ROS_FREE = ('contract', 'model', 'signals', 'recording', 'analysis', 'studies')
ROS_PREFIXES = ('rclpy', 'rcl_interfaces', 'rosgraph_msgs', 'builtin_interfaces')
MAX_LINES = 500
#: third-party private modules used on purpose, each in exactly one wrapping module
PRIVATE_DEPENDENCIES = {
    # mcap_ros2 has no public CDR encoder outside its Writer, whose chunking and channel
    # metadata cannot be set as rosbag2 files need
    'mcap_ros2._dynamic': 'drill_twin.recording.cdr',
}


def _modules() -> dict[str, Path]:
    out = {}
    for path in sorted(PKG.rglob('*.py')):
        parts = list(path.relative_to(ROOT).with_suffix('').parts)
        if parts[-1] == '__init__':
            parts = parts[:-1]
        out['.'.join(parts)] = path
    return out


MODULES = _modules()


def _imports(name: str, path: Path):
    """(line, imported module, imported names) of every import in a module, absolute."""
    is_pkg = path.name == '__init__.py'
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield node.lineno, a.name, []
        elif isinstance(node, ast.ImportFrom):
            mod = node.module or ''
            if node.level:
                base = name.split('.')
                base = base if is_pkg else base[:-1]
                base = base[:len(base) - (node.level - 1)]
                mod = '.'.join(base + ([mod] if mod else []))
            yield node.lineno, mod, [a.name for a in node.names]


def _is_ros(module: str) -> bool:
    top = module.split('.')[0]
    return top in ROS_PREFIXES or top.endswith(('_msgs', '_srvs'))


def test_ros_free_layers_never_import_ros():
    offenders = []
    for name, path in MODULES.items():
        parts = name.split('.')
        top_level_module = len(parts) == 2 and path.name != '__init__.py'
        if not (top_level_module or len(parts) > 1 and parts[1] in ROS_FREE):
            continue
        for line, mod, _ in _imports(name, path):
            if _is_ros(mod):
                offenders.append(f'{path.relative_to(ROOT)}:{line} imports {mod}')
    assert not offenders, '\n'.join(offenders)


def test_no_private_names_imported_across_modules():
    offenders = []
    for name, path in MODULES.items():
        for line, mod, names in _imports(name, path):
            if not mod.startswith('drill_twin'):
                if any(part.startswith('_') and not part.startswith('__')
                       for part in mod.split('.')) and PRIVATE_DEPENDENCIES.get(mod) != name:
                    offenders.append(f'{path.relative_to(ROOT)}:{line} imports {mod}')
                continue
            # a private module may be imported only by modules of its own package
            parts = mod.split('.')
            private = [i for i, p in enumerate(parts) if p.startswith('_')
                       and not p.startswith('__')]
            if private and not name.startswith('.'.join(parts[:private[0]]) + '.'):
                offenders.append(f'{path.relative_to(ROOT)}:{line} imports {mod}')
            for n in names:
                own_private_module = (f'{mod}.{n}' in MODULES and name.startswith(mod + '.'))
                if n.startswith('_') and not n.startswith('__') and not own_private_module:
                    offenders.append(f'{path.relative_to(ROOT)}:{line} imports {mod}.{n}')
    assert not offenders, '\n'.join(offenders)


def test_no_import_cycles():
    graph: dict[str, set[str]] = {}
    for name, path in MODULES.items():
        deps = set()
        for _, mod, names in _imports(name, path):
            if not mod.startswith('drill_twin'):
                continue
            for cand in [f'{mod}.{n}' for n in names] + [mod]:
                if cand in MODULES and cand != name:
                    deps.add(cand)
                    break
        graph[name] = deps
    cycles = []
    state: dict[str, int] = {}

    def visit(node: str, stack: list[str]) -> None:
        state[node] = 1
        for dep in sorted(graph.get(node, ())):
            # a package importing its own submodule (re-export) is not a cycle
            if dep.startswith(node + '.') or node.startswith(dep + '.'):
                continue
            if state.get(dep) == 1:
                cycles.append(' -> '.join(stack[stack.index(dep):] + [dep]))
            elif not state.get(dep):
                visit(dep, stack + [dep])
        state[node] = 2

    for n in sorted(graph):
        if not state.get(n):
            visit(n, [n])
    assert not cycles, '\n'.join(cycles)


@pytest.mark.parametrize('name', sorted(MODULES))
def test_modules_stay_small_or_say_why(name):
    path = MODULES[name]
    text = path.read_text()
    n = text.count('\n')
    if n <= MAX_LINES:
        return
    doc = ast.get_docstring(ast.parse(text)) or ''
    assert 'Size:' in doc, (
        f'{path.relative_to(ROOT)} has {n} lines (> {MAX_LINES}); split it by job or say '
        f'why it is one module in a "Size:" line of its docstring')


def test_building_the_command_line_imports_no_heavy_library():
    """Every ``drill-twin`` command builds the whole parser first: it must stay cheap
    (importing the calibration for its key list once cost every command ~0.75 s)."""
    import subprocess
    import sys
    code = ('import sys; from drill_twin.cli.main import build_parser; build_parser(); '
            "heavy = sorted({m.split('.')[0] for m in sys.modules} & {'scipy', 'numba', "
            "'matplotlib', 'rclpy', 'dask', 'mcap', 'mcap_ros2'}); "
            'assert not heavy, heavy')
    subprocess.run([sys.executable, '-c', code], check=True)
