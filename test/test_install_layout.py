"""colcon builds the ament_python install tree, and its ``twin`` executable runs.

ros2cli is not on PyPI, so instead of ``ros2 run drill_twin twin`` this checks what
``ros2 run`` resolves (lib/<pkg>/<exe>, the ament index marker, share/<pkg>/package.xml)
and starts the installed executable with the environment a sourced workspace gives.
"""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import sysconfig
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXECUTABLES = ('twin', 'servo_drive', 'rig', 'accelerometer', 'strain_gauge')
IGNORE = shutil.ignore_patterns('.git', 'build', 'install', 'log', '.venv', '__pycache__',
                                '*.egg-info', '.pytest_cache', '.hypothesis', '*.mcap', 'out')

pytestmark = pytest.mark.slow


@pytest.fixture(scope='module')
def install(tmp_path_factory) -> Path:
    colcon = Path(sys.executable).with_name('colcon')
    if not colcon.exists():
        pytest.skip('colcon is not installed next to this Python (requirements-dev.txt)')
    ws = tmp_path_factory.mktemp('ws')
    shutil.copytree(ROOT, ws / 'src' / 'drill_twin', ignore=IGNORE)
    env = {**os.environ, 'PYTHONDONTWRITEBYTECODE': '1'}
    proc = subprocess.run(
        [str(colcon), 'build', '--base-paths', 'src', '--build-base', 'build',
         '--install-base', 'install', '--event-handlers', 'console_direct-'],
        cwd=ws, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return ws / 'install'


def site_packages(prefix: Path) -> Path:
    rel = Path(sysconfig.get_path('purelib')).relative_to(sysconfig.get_path('data'))
    return prefix / rel


# A developer venv usually holds drill_twin as an *editable* pip install, whose import
# hook (a sys.meta_path finder) outranks PYTHONPATH; it would make the installed
# executables run the source tree and hide a broken install. A real workspace has no such
# hook, so the test removes it (sitecustomize runs after the .pth files).
SHIM = """import sys
sys.meta_path[:] = [f for f in sys.meta_path
                    if not type(f).__module__.startswith('__editable___drill_twin')
                    and not getattr(f, '__module__', '').startswith('__editable___drill_twin')]
"""


def installed_env(install: Path) -> dict[str, str]:
    prefix = install / 'drill_twin'
    shim = install.parent / 'shim'
    shim.mkdir(exist_ok=True)
    (shim / 'sitecustomize.py').write_text(SHIM)
    env = dict(os.environ)
    env['PYTHONPATH'] = os.pathsep.join(
        [str(site_packages(prefix)), str(shim)]
        + [p for p in env.get('PYTHONPATH', '').split(os.pathsep) if p])
    env['AMENT_PREFIX_PATH'] = os.pathsep.join([str(prefix), sys.prefix])
    env['PYTHONUNBUFFERED'] = '1'
    return env


def test_layout(install: Path):
    prefix = install / 'drill_twin'
    for exe in EXECUTABLES:
        path = prefix / 'lib' / 'drill_twin' / exe
        assert path.is_file() and os.access(path, os.X_OK), path
    share = prefix / 'share'
    assert (share / 'drill_twin' / 'package.xml').is_file()
    assert (share / 'ament_index' / 'resource_index' / 'packages' / 'drill_twin').is_file()
    shipped = sorted(p.name for p in (ROOT / 'config').glob('*.yaml'))
    installed = sorted(p.name for p in (share / 'drill_twin' / 'config').glob('*.yaml'))
    assert installed == shipped
    assert (site_packages(prefix) / 'drill_twin' / 'nodes' / 'twin.py').is_file()


def test_installed_package_is_the_one_imported(install: Path):
    out = subprocess.run([sys.executable, '-c', 'import drill_twin; print(drill_twin.__file__)'],
                         env=installed_env(install), cwd=install, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert Path(out.stdout.strip()).is_relative_to(install), out.stdout


def test_installed_twin_publishes_and_exits_cleanly_on_sigint(install: Path, ros_context):
    import rclpy
    from rclpy.node import Node
    from sensor_msgs.msg import JointState

    from drill_twin.nodes.runtime import make_executor
    from conftest import spin_until

    exe = install / 'drill_twin' / 'lib' / 'drill_twin' / 'twin'
    proc = subprocess.Popen([str(exe), '--ros-args', '-p', 'drive_timeout:=0.2'],
                            env=installed_env(install), cwd=install, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    node = Node('install_probe', context=ros_context)
    executor = make_executor('events', ros_context)
    executor.add_node(node)
    got = []
    node.create_subscription(JointState, 'twin/state', got.append, 100)
    try:
        # no drive running: after drive_timeout the twin holds 0 rad/s and keeps publishing
        ok = spin_until(executor, lambda: len(got) >= 50 or proc.poll() is not None, 30.0)
        assert proc.poll() is None, proc.communicate()[0][-3000:]
        assert ok and list(got[-1].name) == ['rotor_x', 'rotor_y', 'rotor_twist']
        proc.send_signal(signal.SIGINT)
        t0 = time.monotonic()
        out, _ = proc.communicate(timeout=10)
        assert proc.returncode == 0, out[-3000:]
        assert time.monotonic() - t0 < 5.0
        assert 'Traceback' not in out, out[-3000:]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        executor.shutdown()
        node.destroy_node()
    del rclpy
