from setuptools import find_packages, setup

package_name = 'inv_auth'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
    ],
    install_requires=['setuptools'],
    zip_safe=False,
    maintainer='inv suite developers',
    maintainer_email='dev@example.com',
    description='Signed requests and setpoints (Ed25519), replay protection, signature audit (ROS-free).',
    license='Apache-2.0',
    entry_points={'console_scripts': ['inv_keys = inv_auth.keys_cli:main']},
)
