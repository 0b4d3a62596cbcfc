"""The four installed executables exist where `ros2 run` looks and answer --help."""

import subprocess
from pathlib import Path

import pytest
from conftest import INSTALL_LIB

EXECUTABLES = ('simulate', 'calibration_node', 'fuse_bag', 'fusion_node')


@pytest.mark.parametrize('name', EXECUTABLES)
def test_help(exe, name):
    p = subprocess.run([exe(name), '--help'], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert p.stdout.startswith(f'usage: {name}'), p.stdout[:200]
    assert 'Traceback' not in p.stderr


def test_ament_index_registers_the_package():
    """What `ros2 run` resolves: the package in the ament index, executables in lib/<pkg>."""
    from ament_index_python.packages import get_package_prefix

    prefix = get_package_prefix('virtual_gyro')
    assert INSTALL_LIB.parent.parent.resolve() == Path(prefix).resolve()
    for name in EXECUTABLES:
        assert (INSTALL_LIB / name).exists()
