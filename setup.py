from glob import glob

from setuptools import find_packages, setup

package_name = 'p2r_ros'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml')),
    ],
    install_requires=['setuptools'],
    extras_require={
        'ray': ['ray'],
        'learned': ['torch==2.13.0', 'transformers==5.27.1'],
    },
    package_data={'p2r_ros': ['weights/*.pt']},
    zip_safe=True,
    maintainer='p2r_ros maintainers',
    maintainer_email='p2r_ros@example.com',
    description='Points2Reward: a dense manipulation reward from one demonstration video.',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'reward_node = p2r_ros.node:main',
            'p2r-demo = p2r_ros.cli.demo:main',
            'p2r-rescore = p2r_ros.cli.rescore:main',
            'p2r-play = p2r_ros.cli.play:main',
            'p2r-sim = p2r_ros.cli.sim:main',
            'p2r-bench = p2r_ros.bench.cli:main',
            'p2r-train = p2r_ros.cli.train:main',
        ],
    },
)
