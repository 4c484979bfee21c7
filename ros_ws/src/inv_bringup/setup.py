from setuptools import find_packages, setup
from glob import glob

package_name = 'inv_bringup'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/scenarios', glob('scenarios/*.yaml')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='inv suite developers',
    maintainer_email='dev@example.com',
    description='Runner, scenarios, recorder, replay, operator CLI.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'recorder_node = inv_bringup.recorder_node:main',
            'runner = inv_bringup.runner:main',
            'admit = inv_bringup.admit:main',
            'replay = inv_bringup.replay:main',
            'reproduce = inv_bringup.reproduce:main',
        ],
    },
)
