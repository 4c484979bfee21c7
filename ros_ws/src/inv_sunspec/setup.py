from setuptools import find_packages, setup

package_name = 'inv_sunspec'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
    ],
    package_data={package_name: ['*.json', '*.yaml']},
    include_package_data=True,
    install_requires=['setuptools'],
    zip_safe=False,
    maintainer='inv suite developers',
    maintainer_email='dev@example.com',
    description='SunSpec Modbus maps from pysunspec2 model definitions, point codec and client (ROS-free).',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            
        ],
    },
)
