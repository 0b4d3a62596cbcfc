from glob import glob

from setuptools import find_packages, setup

package_name = 'virtual_gyro'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*', 'bench']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml')),
        ('share/' + package_name + '/launch', glob('launch/*.py')),
    ] + [
        # each bundled rosbag2 fixture keeps its own directory (metadata.yaml + .mcap)
        ('share/' + package_name + '/' + d, glob(d + '/*')) for d in sorted(glob('bags/*/'))
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='virtual_gyro maintainers',
    maintainer_email='maintainers@virtual-gyro.example.com',
    description='Redundant-gyro array fusion (virtual gyro) for ROS 2 Jazzy.',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'simulate = virtual_gyro.tools.simulate:main',
            'calibration_node = virtual_gyro.tools.calibration_cli:main',
            'fuse_bag = virtual_gyro.tools.fuse_bag:main',
            'fusion_node = virtual_gyro.nodes.fusion_node:main',
        ],
    },
)
