"""The ROS-free core of Points2Reward: numpy in, numpy and floats out. Never imports rclpy."""

from p2r_ros.core.demo import prepare_demo, load_demo_npz, save_demo
from p2r_ros.core.episode import EpisodeScorer, StartResult
from p2r_ros.core.types import DemoTracks, EpisodeRecord, Frame

__all__ = ['DemoTracks', 'EpisodeRecord', 'EpisodeScorer', 'Frame', 'StartResult', 'load_demo_npz',
           'prepare_demo', 'save_demo']
