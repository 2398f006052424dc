"""p2r_ros: Points2Reward as a ROS 2 Jazzy package.

The ROS-free core lives in :mod:`p2r_ros.core`; :mod:`p2r_ros.io` reads bags and videos;
:mod:`p2r_ros.node` is the live node; :mod:`p2r_ros.cli` holds the command-line tools.
"""

__version__ = '0.1.0'
