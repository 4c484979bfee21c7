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
    description='Suite, demo, scenarios, up, operator CLI, load client.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'admit = inv_bringup.admit:main',
        ],
    },
)
