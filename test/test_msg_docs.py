"""msg_docs/ documents every declared parameter, topic and service; the YAML config matches the table."""

from __future__ import annotations

import re
from pathlib import Path

import yaml

from p2r_ros.config import NODE_PARAMETERS, SCORER_PARAMETERS
from p2r_ros.node import PUBLICATIONS, SERVICES, SUBSCRIPTIONS

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / 'msg_docs'


def _docs() -> str:
    return '\n'.join(p.read_text() for p in sorted(DOCS.glob('*.md')))


def test_every_parameter_is_documented_with_its_default():
    text = (DOCS / 'parameters.md').read_text()
    for spec in SCORER_PARAMETERS + NODE_PARAMETERS:
        row = next((line for line in text.splitlines() if line.startswith(f'| `{spec.name}` |')), None)
        assert row is not None, f'parameter {spec.name} is missing from msg_docs/parameters.md'
        default = spec.default
        shown = ('true' if default else 'false') if isinstance(default, bool) else (
            f'"{default}"' if isinstance(default, str) else str(default))
        assert f'`{shown}`' in row, f'{spec.name}: default {shown} not in {row}'


def test_every_topic_and_service_is_documented():
    text = _docs()
    for name, msgtype in {**SUBSCRIPTIONS, **PUBLICATIONS, **SERVICES}.items():
        assert f'`{name}`' in text, f'{name} is missing from msg_docs/'
        assert msgtype in text, f'{msgtype} is missing from msg_docs/'


def test_node_declares_exactly_the_documented_parameters():
    import rclpy

    from p2r_ros.node import RewardNode

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        node = RewardNode(context=ctx)
        builtin = {'use_sim_time', 'start_type_description_service'}  # rclpy's own
        declared = set(node.list_parameters([], 0).names) - builtin
        documented = set(re.findall(r'^\| `([a-z0-9_]+)` \|', (DOCS / 'parameters.md').read_text(), re.M))
        assert declared == documented
        for name in declared:
            assert node.describe_parameter(name).description
        node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)


def test_config_yaml_holds_every_parameter_with_its_default():
    data = yaml.safe_load((ROOT / 'config' / 'p2r_reward.yaml').read_text())
    params = data['/**']['ros__parameters']  # any namespace and node name
    assert set(params) == {s.name for s in SCORER_PARAMETERS + NODE_PARAMETERS}
    for spec in SCORER_PARAMETERS + NODE_PARAMETERS:
        assert params[spec.name] == spec.default, spec.name
