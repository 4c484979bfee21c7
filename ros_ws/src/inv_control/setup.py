from setuptools import find_packages, setup

package_name = 'inv_control'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='inv suite developers',
    maintainer_email='dev@example.com',
    description='The controller logic (ROS-free): setpoint re-verification, plan runner, '
                'gain changes.',
    license='Apache-2.0',
)
