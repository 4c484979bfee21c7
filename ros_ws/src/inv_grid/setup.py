from setuptools import find_packages, setup

package_name = 'inv_grid'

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
    description='The grid node: the feeder power flow every grid period from the loads and '
                'the fleet\'s P, Q; each inverter\'s V_G, rate-limited between solves.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'grid_node = inv_grid.grid_node:main',
        ],
    },
)
