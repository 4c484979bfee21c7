from setuptools import find_packages, setup

package_name = 'inv_core'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    package_data={package_name: ['controller.yaml']},
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', ['inv_core/controller.yaml']),
    ],
    install_requires=['setuptools'],
    zip_safe=False,
    maintainer='inv suite developers',
    maintainer_email='dev@example.com',
    description='Plant model, exact discretisation and control law (ROS-free).',
    license='Apache-2.0',
)
