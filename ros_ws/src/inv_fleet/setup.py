from setuptools import find_packages, setup

package_name = 'inv_fleet'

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
    description='A fleet of inverters: the fleet description, the dispatch split, the '
                'two-phase commit state machine and the dispatcher node.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'dispatcher_node = inv_fleet.dispatcher_node:main',
        ],
    },
)
