"""ament_python setup for virtual_cavity.

colcon (on a ROS 2 install) and pip (on PyPI wheels) both use this file.  The ROS 2
Python wheels are an *extra* (``pip install .[ros]``) and not a hard requirement, so
that a colcon build on a real ROS 2 Jazzy install, where rclpy comes from the distro,
does not look for the PyPI wheel names.
"""
from glob import glob

from setuptools import find_packages, setup

package_name = 'virtual_cavity'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(include=['virtual_cavity', 'virtual_cavity.*',
                                    'llrf_controller', 'llrf_controller.*',
                                    'tuner_controller', 'tuner_controller.*']),
    # the report templates of vcav paper (read with importlib.resources)
    package_data={'virtual_cavity.paper': ['templates/*.md'],
                  # the epics_node's default access-security file (virtual_cavity/epics/ioc.py)
                  'virtual_cavity.epics': ['vcav.acf']},
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', sorted(glob('config/*.yaml'))),
        # ros2 launch virtual_cavity virtual_cavity.launch.py (docs/launch.md)
        ('share/' + package_name + '/launch', sorted(glob('launch/*.launch.py'))),
        # the Foxglove layout of a recorded run (README, "Recordings")
        ('share/' + package_name + '/foxglove', sorted(glob('docs/foxglove/*.json'))),
        # the epics_node's access-security file and the Phoebus display (docs/epics.md)
        ('share/' + package_name + '/epics', sorted(glob('virtual_cavity/epics/*.acf')
                                                    + glob('virtual_cavity/epics/*.bob'))),
    ],
    python_requires='>=3.10',
    install_requires=[
        'numpy>=1.24',
        'scipy>=1.10',
        'pyyaml>=6',
        'matplotlib>=3.7',
        'control>=0.10',
        # the chunk writer (virtual_cavity/storage/mcap_writer.py) writes what mcap 1.6's Writer
        # writes, byte for byte (tested against it): pinned to that release line
        'mcap>=1.6,<1.7',
        'mcap-ros2-support>=0.5',
        'tqdm>=4.60',
        'threadpoolctl>=3',
        'numba>=0.60',
        # the bags' chunk CRC (virtual_cavity/storage/crc.py): 9x zlib's here, the same values
        'zlib-ng>=0.5',
    ],
    extras_require={
        # softioc: the epics_node's embedded IOC (pythonSoftIOC: Channel Access and PV Access
        # from the same records; docs/epics.md)
        'ros': ['ros-jazzy-rclpy[fastrtps]', 'ros-jazzy-common-interfaces', 'softioc>=4.5'],
        # pytest-xdist: `make test` runs the suite on 2 workers (docs/testing.md)
        'test': ['pytest>=7', 'pytest-xdist>=3.5', 'hypothesis>=6', 'ruff>=0.6', 'colcon-core',
                 'colcon-ros',
                 'colcon-python-setup-py', 'dask[distributed]>=2024.1', 'pyarrow>=14',
                 # test_bag_content: another reader of the bags
                 'rosbags>=0.10',
                 # test_epics: independent Channel Access and PV Access clients
                 'pyepics>=3.5', 'p4p>=4.1'],
        # the documentation site: mkdocs.yml, test/test_docs_site.py (mkdocs build --strict)
        'docs': ['mkdocs>=1.6', 'mkdocstrings[python]>=0.26'],
        # vcav sweep --scheduler (a Dask cluster or LocalCluster)
        'sweep': ['dask[distributed]>=2024.1', 'pyarrow>=14'],
    },
    zip_safe=True,
    maintainer='virtual_cavity developers',
    maintainer_email='virtual-cavity@example.org',
    description='Virtual CW TESLA SRF cavity with LLRF and piezo-tuner control loops.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'vcav = virtual_cavity.cli:main',
            'cavity_node = virtual_cavity.ros.cavity_node:main',
            'llrf_node = llrf_controller.node:main',
            'tuner_node = tuner_controller.node:main',
            'recorder_node = virtual_cavity.ros.recorder_node:main',
            'player_node = virtual_cavity.ros.player_node:main',
            'epics_node = virtual_cavity.ros.epics_node:main',
            'cryomodule_node = virtual_cavity.ros.cryomodule_node:main',
            'cryomodule_controllers = virtual_cavity.ros.cryomodule_controllers:main',
        ],
    },
)
