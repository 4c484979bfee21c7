from glob import glob

from setuptools import find_packages, setup

package_name = 'inv_feeder'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/feeders', glob('feeders/*.yaml')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='inv suite developers',
    maintainer_email='dev@example.com',
    description='A distribution feeder under the fleet (ROS-free): the feeder description, '
                'the pandapower network and power flow, per-inverter V_G bounds, the '
                'network check of a dispatch and the OPF anchor.',
    license='Apache-2.0',
)
