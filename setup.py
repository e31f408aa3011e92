"""ament_python package for drill_twin (also installable with plain pip)."""
from glob import glob
import os

from setuptools import find_packages, setup

package_name = 'drill_twin'

NODES = {
    'twin': 'drill_twin.nodes.twin:main',
    'servo_drive': 'drill_twin.nodes.servo_drive:main',
    'rig': 'drill_twin.nodes.rig:main',
    'accelerometer': 'drill_twin.nodes.sensors:main_accelerometer',
    'strain_gauge': 'drill_twin.nodes.sensors:main_strain_gauge',
    'analysis': 'drill_twin.nodes.analysis:main',
    'recorder': 'drill_twin.nodes.recorder:main',
    'replay': 'drill_twin.nodes.replay:main',
    'foxglove_bridge': 'drill_twin.nodes.foxglove_bridge:main',
}

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'bench']),
    package_data={'drill_twin': ['contract/msgdefs/*.msg']},
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        (os.path.join('share', package_name, 'config'), glob('config/*.yaml')),
        (os.path.join('share', package_name, 'config', 'foxglove'),
         glob('config/foxglove/*.json')),
    ],
    python_requires='>=3.10',
    install_requires=[
        'numpy>=1.26',
        'scipy>=1.11',
        'numba>=0.59',
        'mcap>=1.1',
        'mcap-ros2-support>=0.5',
        'pyyaml>=6',
        'tqdm>=4.60',
        'matplotlib>=3.7',
        'dask[distributed]>=2024.1',
        'foxglove-sdk>=0.30',
    ],
    zip_safe=True,
    maintainer='drill_twin developers',
    maintainer_email='drill-twin@example.com',
    description='Drill-string rig digital twin: virtual DAQ, servo drive, twin, analysis, MCAP.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [f'{exe} = {target}' for exe, target in NODES.items()]
        + ['drill-twin = drill_twin.cli.main:main'],
    },
)
