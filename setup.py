"""ament_python package setup: builds with colcon on a full ROS 2 install and with pip in a venv."""
import os
from glob import glob

from setuptools import setup

package_name = 'shape_estimator'


def config_data_files():
    """Install config/ (parameters, DDS profile, models) under share/shape_estimator/config."""
    entries = []
    for directory, _, files in os.walk('config'):
        paths = [os.path.join(directory, f) for f in sorted(files)]
        if paths:
            entries.append((os.path.join('share', package_name, directory), paths))
    return entries


setup(
    name=package_name,
    version='0.1.0',
    packages=['shape_estimator', 'shape_estimator.cli', 'shape_estimator.bilinear', 'msg_adapters'],
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/launch', sorted(glob('launch/*.launch.py'))),
        # colcon.pkg registers these: the command-line tools on PATH in a sourced colcon workspace
        ('share/' + package_name + '/hook', sorted(glob('hook/shape_estimator_cli.*'))),
    ] + config_data_files(),
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='shape_estimator maintainers',
    maintainer_email='maintainers@shape-estimator.invalid',
    description='Certifiably optimal, outlier-robust 3D pose and shape from 2D keypoints.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'shape_estimator_node = shape_estimator.node:main',
            'shape_estimator_lifecycle_node = shape_estimator.node:lifecycle_main',
            'shape-estimate = shape_estimator.cli.estimate:main',
            'shape-model = shape_estimator.cli.model:main',
            'shape-synth = shape_estimator.cli.synth:main',
            'shape-bag = shape_estimator.cli.bag:main',
            'shape-eval = shape_estimator.cli.evaluate:main',
        ],
    },
)
