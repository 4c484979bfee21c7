from setuptools import find_packages, setup

package_name = 'inv_identify'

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
    description='Identification of the running plant (R, L) from a bag, its parameter file, '
                'and the plant alarm (ROS-free).',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'identify = inv_identify.cli:main',
        ],
    },
)
