"""ament_python packaging of ibvs_ilqg_ros, for colcon and for pip alike.

colcon reads setup.cfg's ``install_scripts`` and puts the console scripts in ``lib/<pkg>/``,
where ``ros2 run`` looks. pip ignores it, so a wheel build also ships a small launcher per
executable in ``lib/<pkg>/`` (data files land under the venv prefix) that runs the venv's
Python. Executables are the ``nodes/*_node.py`` modules of the package, each with a ``main()``.
"""

import sys
from glob import glob
from pathlib import Path

from setuptools import find_packages, setup

package_name = 'ibvs_ilqg_ros'
here = Path(__file__).resolve().parent
nodes = sorted(p.stem for p in (here / package_name / 'nodes').glob('*_node.py'))

data_files = [
    ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
    ('share/' + package_name, ['package.xml']),
    ('share/' + package_name + '/config', sorted(glob('config/*.yaml'))),
]
LAUNCHER = """#!/bin/sh
# ros2 run entry point of a pip install: <prefix>/lib/{pkg}/{exe} runs <prefix>/bin/python.
prefix=$(cd "$(dirname "$0")/../.." && pwd)
exec "$prefix/bin/python" -m {pkg}.nodes.{exe} "$@"
"""


def launchers() -> list[str]:
    """Write one launcher per executable under build/ and return their paths."""
    out = Path('build') / 'launchers'
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for exe in nodes:
        path = out / exe
        path.write_text(LAUNCHER.format(pkg=package_name, exe=exe))
        path.chmod(0o755)
        paths.append(str(path))
    return paths


if {'bdist_wheel', 'editable_wheel'} & set(sys.argv):
    data_files.append(('lib/' + package_name, launchers()))

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=data_files,
    # What the package imports at runtime, besides rclpy and the ROS message packages (those
    # come from ROS, not from PyPI: package.xml lists them). rosbags only for the tools/ modules.
    install_requires=['setuptools', 'numpy', 'numba', 'opencv-python-headless', 'PyYAML'],
    extras_require={'tools': ['rosbags', 'mcap']},  # mcap: bag_recovery reads damaged MCAP
    zip_safe=True,
    maintainer='ibvs_ilqg_ros maintainers',
    maintainer_email='maintainers@example.org',
    description='Image-based visual servoing with an iLQG non-linear MPC (Wu et al. 2020).',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [f'{n} = {package_name}.nodes.{n}:main' for n in nodes],
    },
)
