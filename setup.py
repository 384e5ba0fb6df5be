"""Python packaging of cvdsfm_ros for pip installs (interfaces come from CMake, see Makefile)."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = 'cvdsfm_ros'
NODES = ['tile_server', 'cross_view_prior', 'feature_matcher', 'mapper', 'bag_player']

setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(include=[PACKAGE, PACKAGE + '.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE]),
        ('share/' + PACKAGE, ['package.xml']),
        ('share/' + PACKAGE + '/config', glob('config/*.yaml') + glob('config/*.xml')),
        ('share/' + PACKAGE + '/launch', glob('launch/*.py')),
    ],
    install_requires=[],  # pinned in requirements.txt / constraints.txt
    zip_safe=False,
    maintainer='cvdsfm_ros maintainers',
    maintainer_email='maintainers@cvdsfm-ros.org',
    description='Online multi-altitude camera localization after CVD-SfM (ROS 2 Jazzy).',
    license='BSD-3-Clause',
    python_requires='>=3.10',
    entry_points={
        'console_scripts': ['cvdsfm = cvdsfm_ros.cli:main'] + [
            f'{node} = cvdsfm_ros.nodes.{node}:main' for node in NODES],
    },
)
