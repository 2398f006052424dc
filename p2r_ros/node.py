"""The live reward node ``p2r_reward``: camera topics in, one Float32 reward per frame out.

rclpy glue around one :class:`p2r_ros.live.LivePipeline`, which does the work without ROS: the
node declares the parameters, hands every message, service call, parameter change and timer tick
to the pipeline, and publishes what it gives back. See ``msg_docs/`` for the interface.
"""

from __future__ import annotations

import functools
import signal
import sys
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import TransformStamped
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.exceptions import ParameterException
from rclpy.duration import Duration
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from std_msgs.msg import Float32
from std_srvs.srv import Trigger

from p2r_ros.config import ALL_SPECS, NOW, ParamSpec
from p2r_ros.core import cvthreads
from p2r_ros.errors import P2RError
from p2r_ros.io import images
from p2r_ros.io.bag import CameraTopics
from p2r_ros.live import LivePipeline, Scored

NODE_NAME = 'p2r_reward'
SWITCH_INTERVAL_S = 0.0005  # the GIL switch interval of the node process
TICK_S = 0.05  # how often the pipeline's timeouts are checked
#: Service requests waiting to be answered (the middleware drops the oldest beyond it; ROS's default is 10,
#: which lost all but ~20 of a burst of 400). Each answer takes microseconds to ms (an end up to 2 s).
SERVICE_QUEUE_DEPTH = 1000
STOP_ACK_S = 2.0  # at a signal, how long the episode's return may take to reach its subscribers
RELIABLE = ReliabilityPolicy.RELIABLE
#: Topics with their types and QoS, and services (documented in msg_docs/; relative or private names).
_RAW_SUBSCRIPTIONS = {'color/image_raw': 'sensor_msgs/msg/Image', 'depth/image_raw': 'sensor_msgs/msg/Image',
                 'color/camera_info': 'sensor_msgs/msg/CameraInfo', 'agent_mask': 'sensor_msgs/msg/Image'}
#: image_transport's compressed subtopics, subscribed instead of the raw topic where color_transport /
#: depth_transport ask (the resolved, remapped raw topic plus the transport's name).
COMPRESSED_SUBSCRIPTIONS = {'color/image_raw/compressed': 'sensor_msgs/msg/CompressedImage',
                            'depth/image_raw/compressedDepth': 'sensor_msgs/msg/CompressedImage'}
SUBSCRIPTIONS = {**_RAW_SUBSCRIPTIONS, **COMPRESSED_SUBSCRIPTIONS}
PUBLICATIONS = {'~/reward': 'std_msgs/msg/Float32', '~/episode_return': 'std_msgs/msg/Float32',
                '~/debug_image': 'sensor_msgs/msg/Image', '/diagnostics': 'diagnostic_msgs/msg/DiagnosticArray'}
#: The colour camera's pose in the world (calibrated cameras; view_warp): latched, as a static transform is.
CAMERA_POSE = 'camera_pose'
SERVICES = {'~/start_episode': 'std_srvs/srv/Trigger', '~/end_episode': 'std_srvs/srv/Trigger'}
QOS = {'~/reward': QoSProfile(depth=100, reliability=RELIABLE),
       '~/episode_return': QoSProfile(depth=1, reliability=RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL),
       '~/debug_image': QoSProfile(depth=2, reliability=RELIABLE),
       '/diagnostics': QoSProfile(depth=10, reliability=RELIABLE),
       **{name: qos_profile_sensor_data for name in SUBSCRIPTIONS},
       CAMERA_POSE: QoSProfile(depth=1, reliability=RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL),
       **{name: QoSProfile(depth=SERVICE_QUEUE_DEPTH, reliability=RELIABLE) for name in SERVICES}}
RCLError = _rclpy.RCLError
_LEVELS = {'ok': DiagnosticStatus.OK, 'warn': DiagnosticStatus.WARN, 'error': DiagnosticStatus.ERROR}


def descriptor(spec: ParamSpec) -> ParameterDescriptor:
    """The ROS descriptor of a parameter: description with unit and when a change applies, range, choices."""
    when = '' if spec.applies == NOW else ' A change takes effect at the next episode.'
    d = ParameterDescriptor(description=spec.description + (f' [{spec.unit}]' if spec.unit else '') + when)
    if spec.choices:
        d.additional_constraints = 'one of: ' + ', '.join(spec.choices)
    if spec.kind is int and spec.low is not None:
        d.integer_range = [IntegerRange(from_value=int(spec.low), to_value=int(spec.high), step=1)]
    elif spec.kind is float and spec.low is not None:
        d.floating_point_range = [FloatingPointRange(from_value=float(spec.low), to_value=float(spec.high), step=0.0)]
    return d


class RewardNode(Node):
    """ROS 2 glue: parameters, subscriptions, services and publishers around one :class:`LivePipeline`."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        values = {s.name: self.declare_parameter(s.name, s.default, descriptor(s)).value for s in ALL_SPECS.values()}
        topics = CameraTopics(*(self.resolve_topic_name(name) for name in _RAW_SUBSCRIPTIONS))
        types = {'~/reward': Float32, '~/episode_return': Float32, '~/debug_image': Image,
                 '/diagnostics': DiagnosticArray}
        self._pubs = {name: self.create_publisher(types[name], name, QOS[name]) for name in PUBLICATIONS}
        self.pipeline = LivePipeline(values, topics=topics, sink=self)
        self.add_on_set_parameters_callback(self._check_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        # Images arrive serialized (raw=True) and are read in place by the pipeline: rclpy's deserialisation
        # would copy every pixel buffer into Python objects on the executor thread.
        self._streams: dict[str, tuple[str, Any]] = {}  # role -> (topic subscribed, subscription)
        self._follow_streams()
        self.create_subscription(TransformStamped, CAMERA_POSE, self.pipeline.camera_pose, QOS[CAMERA_POSE])
        for name, call in (('~/start_episode', self.pipeline.start_episode), ('~/end_episode', self.pipeline.end_episode)):
            self.create_service(Trigger, name, functools.partial(self._answer, call), qos_profile=QOS[name])
        self.create_timer(TICK_S, self._tick)

    def _check_parameters(self, params: list[Any]) -> SetParametersResult:
        reason = self.pipeline.check({p.name: p.value for p in params})
        return SetParametersResult(successful=not reason, reason=reason)

    def _apply_parameters(self, params: list[Any]) -> None:
        for note in self.pipeline.apply({p.name: p.value for p in params}):
            self.get_logger().info(note)

    def _follow_streams(self) -> None:
        """Subscribe to colour, and to depth and agent_mask exactly while the pipeline pairs colour with them, each
        on the topic and in the type its transport says (raw: Image, read in place; compressed: CompressedImage)."""
        for role, name in (('color', 'color/image_raw'), ('info', 'color/camera_info'), ('depth', 'depth/image_raw'),
                           ('mask', 'agent_mask')):
            wanted = role in ('color', 'info') or role in self.pipeline.companions
            topic = self.pipeline.topics.of(role) if role == 'info' else self.pipeline.subscribed(role) if wanted else ''
            have = self._streams.get(role)
            if have is not None and have[0] != topic:
                self.destroy_subscription(self._streams.pop(role)[1])
                have = None
            if not wanted or have is not None:
                continue
            # (The topics are resolved: a remapped relative name, a camera preset's, or image_transport's subtopic.)
            if role == 'info':
                sub = self.create_subscription(CameraInfo, topic, self.pipeline.camera_info, QOS[name])
            else:
                raw = topic == self.pipeline.topics.of(role)
                sub = self.create_subscription(
                    Image if raw else CompressedImage, topic,
                    functools.partial(self.pipeline.push if raw else self.pipeline.push_compressed, role),
                    QOS[name], raw=True)
            self._streams[role] = (topic, sub)

    def topic_types(self) -> dict[str, list[str]]:
        """The graph's topics and their types (the pipeline's hint where a camera publishes another transport)."""
        return dict(self.get_topic_names_and_types())

    def _answer(self, call: Any, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        answer = call()
        response.success, response.message = answer.success, answer.message
        return response

    def _tick(self) -> None:
        diag = self.pipeline.tick()
        self._follow_streams()
        if diag is None:
            return
        status = DiagnosticStatus(level=_LEVELS[diag.level], name=f'{self.get_name()}: reward pipeline',
                                  message=diag.message, hardware_id='p2r_ros',
                                  values=[KeyValue(key=k, value=v) for k, v in diag.values.items()])
        arr = DiagnosticArray(status=[status])
        arr.header.stamp = self.get_clock().now().to_msg()
        self._pubs['/diagnostics'].publish(arr)

    # -- the pipeline's sink --------------------------------------------------------------------
    def reward(self, scored: Scored) -> None:
        self._pubs['~/reward'].publish(Float32(data=scored.reward))
        if scored.overlay is not None:
            f = images.image_fields(scored.overlay.render(), 'rgb8')
            msg = Image(height=f['height'], width=f['width'], encoding=f['encoding'], is_bigendian=f['is_bigendian'],
                        step=f['step'], data=f['data'])
            msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(scored.stamp_ns, 1_000_000_000)
            self._pubs['~/debug_image'].publish(msg)

    def episode_return(self, value: float) -> None:
        self._pubs['~/episode_return'].publish(Float32(data=value))

    def log(self, level: str, text: str) -> None:  # the pipeline throttles its warnings, by kind
        logger = self.get_logger()  # (rclpy wants one severity per call site)
        if level == 'warn':
            logger.warning(text)
        elif level == 'error':
            logger.error(text)
        else:
            logger.info(text)

    def finish(self, why: str) -> None:
        """Before the node stops: end the episode (its return published, and logged with ``why``)."""
        if self.pipeline.episode_state == 'idle':
            return
        answer = self.pipeline.end_episode()
        (self.get_logger().info if answer.success else self.get_logger().warning)(f'{why}: {answer.message}')
        self._pubs['~/episode_return'].wait_for_all_acked(Duration(seconds=STOP_ACK_S))

    def destroy_node(self) -> None:
        self.pipeline.close()
        super().destroy_node()


USAGE_EPILOG = '''ROS arguments follow --ros-args, e.g.
  reward_node --ros-args --params-file config/p2r_reward.yaml -p demo_path:=demo.npz \\
    -r color/image_raw:=/camera/color/image_raw -r depth/image_raw:=/camera/depth/image_raw \\
    -r color/camera_info:=/camera/color/camera_info
Topics, services and parameters: msg_docs/ (README.md, topics.md, services.md, parameters.md).'''


def parse_cli(argv: list[str]) -> None:
    """Check the arguments that are not ROS arguments: ``--help`` prints the usage and exits 0, anything else
    unknown exits 2 with the usage (argparse's convention), before any ROS set-up."""
    import argparse

    from rclpy.utilities import remove_ros_args

    parser = argparse.ArgumentParser(prog='reward_node', description=__doc__.splitlines()[0],
                                     epilog=USAGE_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.parse_args(remove_ros_args(args=list(argv))[1:])


def main(args: list[str] | None = None) -> int:
    parse_cli(sys.argv if args is None else args)
    # The executor thread (receiving images) and the worker (scoring) share the GIL; a shorter
    # switch interval than Python's 5 ms lets received images through sooner (docs/performance.md).
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    cvthreads.single_threaded()  # per-frame OpenCV calls are faster without its thread pool
    node = None
    stop: list[str] = []  # the signal that asks the node to stop
    try:
        # Our own handlers: rclpy's would shut the context down at once, before the episode could be ended.
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda num, _: stop.append(signal.Signals(num).name))
        node = RewardNode()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        while rclpy.ok() and not stop:
            executor.spin_once(timeout_sec=0.1)
        if stop:
            node.finish(f'{stop[0]} received; the episode is ended before the node stops')
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (P2RError, ParameterException, RCLError) as err:  # a bad parameter or argument: one line, exit 2
        print(f'reward_node: error: {str(err).splitlines()[0]}', file=sys.stderr)
        return 2
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
