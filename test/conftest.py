"""Shared pytest set-up: the installed executables and an isolated ROS graph per test.

`make test` builds the package with colcon first; when pytest is started by hand
without that, the session fixture builds it once.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
INSTALL_LIB = ROOT / 'install' / 'virtual_gyro' / 'lib' / 'virtual_gyro'
BAGS = ROOT / 'bags'
REALDATA = ROOT.parent / 'shared' / 'realdata'

# keep DDS traffic of the test run on this host
os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')


def _source_install() -> None:
    """What `source install/setup.bash` gives, for a pytest started without it."""
    prefix = ROOT / 'install' / 'virtual_gyro'
    site = prefix / 'lib' / f'python{sys.version_info.major}.{sys.version_info.minor}' / 'site-packages'
    for var, entry in (('PYTHONPATH', site), ('AMENT_PREFIX_PATH', prefix)):
        parts = [p for p in os.environ.get(var, '').split(os.pathsep) if p]
        if str(entry) not in parts:
            os.environ[var] = os.pathsep.join([str(entry), *parts])


_source_install()


def _ensure_installed() -> None:
    if (INSTALL_LIB / 'simulate').exists():
        return
    subprocess.run(
        [sys.executable, '-m', 'colcon', '--log-base', str(ROOT / 'log'), 'build',
         '--base-paths', str(ROOT), '--build-base', str(ROOT / 'build'),
         '--install-base', str(ROOT / 'install'), '--packages-select', 'virtual_gyro'],
        cwd=ROOT, check=True, stdout=subprocess.DEVNULL)


def executable(name: str) -> str:
    """Path of an installed console script, as `ros2 run virtual_gyro <name>` would run it."""
    _ensure_installed()
    path = INSTALL_LIB / name
    if not path.exists():
        pytest.fail(f'{path} is not installed; run `make build`')
    return str(path)


@pytest.fixture(scope='session')
def exe():
    """``exe('simulate')`` -> path of the installed executable."""
    return executable


_next_domain = [int(os.environ.get('VG_TEST_DOMAIN_BASE', '40')) + (os.getpid() % 50)]


@pytest.fixture
def ros_domain(monkeypatch) -> int:
    """A ROS_DOMAIN_ID of its own for one test (set in this process and inherited by children)."""
    _next_domain[0] = 1 + (_next_domain[0] % 200)
    dom = _next_domain[0]
    monkeypatch.setenv('ROS_DOMAIN_ID', str(dom))
    return dom
