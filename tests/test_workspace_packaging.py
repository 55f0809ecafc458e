"""Both packages install as ROS 2 ament_python packages, under pip and under colcon.

``ros2 run <pkg> <exe>`` looks for ``<prefix>/lib/<pkg>/<exe>`` of the package's ament prefix;
``ament_index_python`` finds a package through its resource marker. These tests check that both
hold for the venv's install, for a plain (non-editable) pip install and for ``colcon build``.
"""

from __future__ import annotations

import ast
import os
import re
import shutil
import signal
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
from conftest import REPO

PACKAGES = ('ibvs_ilqg_ros', 'ibvs_sim_ros')


def executables(pkg: str) -> list[str]:
    """The package's executables: one per ``nodes/*_node.py`` module (see its setup.py)."""
    return sorted(p.stem for p in (REPO / pkg / pkg / 'nodes').glob('*_node.py'))


def config_files(pkg: str) -> list[str]:
    return sorted(p.name for p in (REPO / pkg / 'config').glob('*.yaml'))


ALL_EXES = [(pkg, exe) for pkg in PACKAGES for exe in executables(pkg)]


def check_install_tree(prefix: Path, pkg: str) -> None:
    """A prefix holds the marker, package.xml, the config files and every executable."""
    marker = prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / pkg
    assert marker.is_file(), f'missing resource marker {marker}'
    assert (prefix / 'share' / pkg / 'package.xml').is_file()
    for name in config_files(pkg):
        assert (prefix / 'share' / pkg / 'config' / name).is_file(), f'missing config {name}'
    for exe in executables(pkg):
        path = prefix / 'lib' / pkg / exe
        assert path.is_file(), f'missing executable {path}'
        assert os.access(path, os.X_OK), f'not executable: {path}'


@pytest.mark.parametrize('pkg', PACKAGES)
def test_package_xml_is_format_3_ament_python_with_its_real_dependencies(pkg):
    root = ET.parse(REPO / pkg / 'package.xml').getroot()
    assert root.get('format') == '3'
    assert root.findtext('name') == pkg
    assert root.find('export').findtext('build_type') == 'ament_python'
    declared = {e.text for e in root.iter() if e.tag.endswith('depend')}
    # every ROS package the code imports is a declared dependency
    imported = set()
    for source in (REPO / pkg / pkg).rglob('*.py'):
        for node in ast.walk(ast.parse(source.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                imported.add(node.module.split('.')[0])
            elif isinstance(node, ast.Import):
                imported.update(a.name.split('.')[0] for a in node.names)
    ros = {
        m for m in imported if re.fullmatch(r'\w+_msgs|\w+_interfaces|rclpy|ament_index_python', m)
    }
    ros |= {m for m in PACKAGES if m in imported and m != pkg}
    assert ros <= declared, f'{pkg} imports {sorted(ros - declared)} without declaring them'
    for module, key in (
        ('numpy', 'python3-numpy'),
        ('numba', 'python3-numba'),
        ('cv2', 'python3-opencv'),
        ('yaml', 'python3-yaml'),
    ):
        if module in imported:
            assert key in declared, f'{pkg} imports {module} without <exec_depend>{key}'


@pytest.mark.parametrize('pkg', PACKAGES)
def test_ament_index_finds_the_venv_install(pkg):
    from ament_index_python.packages import get_package_prefix, get_package_share_directory

    share = Path(get_package_share_directory(pkg))
    assert share.name == pkg
    check_install_tree(Path(get_package_prefix(pkg)), pkg)


@pytest.mark.slow
@pytest.mark.parametrize(('pkg', 'exe'), ALL_EXES)
def test_executable_starts_and_stops_cleanly_on_sigint(pkg, exe, tmp_path, rclpy_context):
    """``<prefix>/lib/<pkg>/<exe>`` (what ros2 run starts) runs, joins the ROS graph and exits
    0 on SIGINT."""
    import rclpy
    from ament_index_python.packages import get_package_prefix
    from ros_harness import Rig

    path = Path(get_package_prefix(pkg)) / 'lib' / pkg / exe
    log = tmp_path / 'out.log'
    probe = Rig(rclpy_context, rclpy.create_node('packaging_probe', context=rclpy_context))
    with log.open('w') as out:
        proc = subprocess.Popen([str(path)], stdout=out, stderr=subprocess.STDOUT)
        try:
            up = probe.spin_until(
                lambda: (
                    proc.poll() is not None
                    or (exe, '/') in probe.nodes[0].get_node_names_and_namespaces()
                ),
                30.0,
                period=0.05,
            )
            assert up and proc.poll() is None, f'{exe} exited early:\n{log.read_text()}'
            proc.send_signal(signal.SIGINT)
            rc = proc.wait(timeout=15)
        finally:
            probe.close()
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    assert rc == 0, f'{exe} exited {rc} on SIGINT:\n{log.read_text()}'
    assert 'Traceback' not in log.read_text(), log.read_text()


@pytest.mark.slow
def test_plain_pip_install_puts_executables_in_lib_pkg(tmp_path):
    """A non-editable pip install (no colcon) also gives ros2 run its lib/<pkg>/<exe>."""
    prefix = tmp_path / 'prefix'
    build = tmp_path / 'src'
    for pkg in PACKAGES:  # build from a copy: setup.py writes its launchers under build/
        shutil.copytree(
            REPO / pkg, build / pkg, ignore=shutil.ignore_patterns('build', '*.egg-info')
        )
    # --ignore-installed: else pip uninstalls the venv's own copy before installing to --prefix
    cmd = [
        sys.executable,
        '-m',
        'pip',
        'install',
        '-q',
        '--no-deps',
        '--no-build-isolation',
        '--ignore-installed',
        '--disable-pip-version-check',
        '--prefix',
        str(prefix),
    ] + [str(build / p) for p in PACKAGES]
    subprocess.run(cmd, check=True, capture_output=True, timeout=300)
    for pkg in PACKAGES:
        check_install_tree(prefix, pkg)
        for exe in executables(pkg):
            text = (prefix / 'lib' / pkg / exe).read_text()
            assert f'-m {pkg}.nodes.{exe}' in text


@pytest.mark.slow
def test_colcon_build_install_tree(tmp_path):
    """``colcon build`` (colcon-core, colcon-ros from PyPI) builds both packages for ros2 run."""
    for pkg in PACKAGES:
        shutil.copytree(
            REPO / pkg, tmp_path / pkg, ignore=shutil.ignore_patterns('build', '*.egg-info')
        )
    proc = subprocess.run(
        ['colcon', 'build', '--base-paths', '.'],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    for pkg in PACKAGES:
        assert f'Finished <<< {pkg}' in proc.stdout
        prefix = tmp_path / 'install' / pkg
        check_install_tree(prefix, pkg)
        for exe in executables(pkg):
            assert exe in (prefix / 'lib' / pkg / exe).read_text()
