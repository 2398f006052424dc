"""What the command-line tools share: config loading, topic flags, and turning errors into one line.

As in ros2cli, the commands (``cli/``) parse arguments, call the library and print; the work lives in
library modules (:mod:`p2r_ros.rescore`, :mod:`p2r_ros.sim.dataset`, :mod:`p2r_ros.core`).
"""

from __future__ import annotations

import argparse
import functools
import sys
from dataclasses import replace
from typing import Any, Callable, NoReturn

from p2r_ros.config import load_parameters_yaml, node_config, scorer_config, split_parameters
from p2r_ros.errors import P2RError
from p2r_ros.io.bag import TRANSPORTS, CameraTopics
from p2r_ros.io.presets import CAMERA_CHOICES, preset_topics


class ArgumentParser(argparse.ArgumentParser):
    """argparse with a bad argument reported in one line (``prog: error: ...``), exit status 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f'{self.prog}: error: {message} (see {self.prog} --help)\n')


def add_topic_flags(p: argparse.ArgumentParser, prefix: str = '') -> None:
    """--color-topic, --depth-topic, --camera-info-topic, --agent-mask-topic (defaults: the sim recorder's)."""
    d = CameraTopics()
    p.add_argument(f'--{prefix}color-topic', default=d.color, help=f'colour image topic (default {d.color})')
    p.add_argument(f'--{prefix}depth-topic', default=d.depth, help=f'depth topic, "" for none (default {d.depth})')
    p.add_argument(f'--{prefix}camera-info-topic', default=d.camera_info,
                   help=f'CameraInfo topic (default {d.camera_info})')
    p.add_argument(f'--{prefix}agent-mask-topic', default=d.agent_mask,
                   help=f'agent mask topic, "" for none (default {d.agent_mask})')
    p.add_argument(f'--{prefix}camera', default='', choices=CAMERA_CHOICES, metavar='PRESET',
                   help='a camera driver\'s topic layout (realsense, orbbec, zed, sim: msg_docs/topics.md); it replaces '
                        'the topic flags')
    p.add_argument(f'--{prefix}transport', default=d.transport, choices=TRANSPORTS,
                   help='where a bag has a camera stream raw and also as image_transport\'s <topic>/compressed '
                        '(colour, jpeg/png) or <topic>/compressedDepth (depth): which one is read. auto (default): '
                        'raw where there is raw, else the compressed one')


def topics_from(args: argparse.Namespace, prefix: str = '') -> CameraTopics:
    g = lambda name: getattr(args, prefix + name)  # noqa: E731
    given = CameraTopics(color=g('color_topic'), depth=g('depth_topic'), camera_info=g('camera_info_topic'),
                         agent_mask=g('agent_mask_topic'))
    return replace(preset_topics(getattr(args, prefix + 'camera', '') or '', given),
                   transport=getattr(args, prefix + 'transport', 'auto'))


def add_config_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument('--config', help="the node's YAML params file (share/p2r_ros/config/p2r_reward.yaml layout)")
    p.add_argument('--set', action='append', default=[], metavar='NAME=VALUE',
                   help='override one parameter, e.g. --set matcher=sift (repeatable)')


def _parse_value(text: str) -> Any:
    """A YAML scalar, except that only true and false are booleans (``view_warp=off`` is the string off)."""
    import yaml

    value = yaml.safe_load(text)
    if isinstance(value, bool) and text.strip().lower() not in ('true', 'false'):
        return text.strip()
    return value


def parse_overrides(items: list[str] | None) -> dict[str, Any]:
    """``--set NAME=VALUE`` items as a dict (values read as YAML scalars)."""
    values: dict[str, Any] = {}
    for item in items or []:
        if '=' not in item:
            msg = f'--set takes NAME=VALUE, got {item!r}'
            raise P2RError(msg)
        k, v = item.split('=', 1)
        values[k.strip()] = _parse_value(v)
    return values


def configs_from(args: argparse.Namespace) -> tuple[Any, Any]:
    """(ScorerConfig, NodeConfig) from --config and --set."""
    values = load_parameters_yaml(args.config) if getattr(args, 'config', None) else {}
    values.update(parse_overrides(getattr(args, 'set', None)))
    scorer, node = split_parameters(values)
    return scorer_config(scorer), node_config(node)


def cli_errors(prog: str) -> Callable[[Callable[..., int]], Callable[..., int]]:
    """Decorate a main(): a P2RError becomes one line on stderr and exit status 2, and the exit of argparse
    (a bad argument, ``--help``) a return value, so that ``main(argv)`` returns in every case."""

    def deco(fn: Callable[..., int]) -> Callable[..., int]:
        @functools.wraps(fn)
        def wrapper(*a: Any, **kw: Any) -> int:
            try:
                return fn(*a, **kw)
            except P2RError as err:
                print(f'{prog}: error: {err}', file=sys.stderr)
                return 2
            except KeyboardInterrupt:
                print(f'{prog}: interrupted', file=sys.stderr)
                return 130
            except SystemExit as done:
                return done.code if isinstance(done.code, int) else (0 if done.code is None else 2)

        return wrapper

    return deco
