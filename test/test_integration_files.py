"""The RViz2 config and the Foxglove layout show what the recognition node publishes.

Every topic either file names is one a real recognition node (in-process, Gardens Point
database) publishes, with the message type the display expects; both files are installed
(setup.py) and named in docs/ros_nodes.md.
"""

import json
from pathlib import Path

import pytest
import yaml
from rclpy.parameter import Parameter

from fmap_vpr.ros.node_parameters import MAP_FRAME_DEFAULT
from fmap_vpr.ros.place_match import REQUIRED_FIELDS
from fmap_vpr.ros.recognition_node import RecognitionNode

REPO = Path(__file__).resolve().parents[1]
RVIZ = REPO / 'integration' / 'fmap_vpr.rviz'
FOXGLOVE = REPO / 'integration' / 'fmap_vpr.foxglove.json'
#: RViz2 display class -> the message type it shows.
RVIZ_TYPES = {'rviz_default_plugins/PoseWithCovariance':
              'geometry_msgs/msg/PoseWithCovarianceStamped',
              'rviz_default_plugins/PoseArray': 'geometry_msgs/msg/PoseArray',
              'rviz_default_plugins/PointCloud2': 'sensor_msgs/msg/PointCloud2',
              'rviz_default_plugins/Image': 'sensor_msgs/msg/Image'}


def _published(context, databases) -> dict[str, str]:
    node = RecognitionNode(context=context, parameter_overrides=[
        Parameter('reference_db', value=str(databases['map']))])
    try:
        return {name: types[0] for name, types in
                node.get_publisher_names_and_types_by_node('recognition_node', '/')}
    finally:
        node.destroy_node()


@pytest.mark.slow
def test_rviz_config_topics_are_the_nodes(context, databases):
    published = _published(context, databases)
    config = yaml.safe_load(RVIZ.read_text())['Visualization Manager']
    assert config['Global Options']['Fixed Frame'] == MAP_FRAME_DEFAULT
    shown = {d['Topic']['Value']: d for d in config['Displays'] if 'Topic' in d}
    assert set(shown) == {'/place_pose', '/recognition_node/candidates', '/place_match',
                          '/recognition_node/match_image'}
    for topic, display in shown.items():
        assert published.get(topic) == RVIZ_TYPES[display['Class']], topic
    cloud = shown['/place_match']
    assert cloud['Channel Name'] in REQUIRED_FIELDS  # coloured by a field the cloud has


def test_foxglove_layout_topics_are_the_nodes(context, databases):
    published = _published(context, databases)
    layout = json.loads(FOXGLOVE.read_text())
    panels = layout['configById']
    topics = set(panels['3D!fmap_vpr']['topics'])
    topics |= {panels['Image!fmap_vpr']['imageMode']['imageTopic'],
               panels['RawMessages!fmap_vpr']['topicPath'],
               panels['DiagnosticSummary!fmap_vpr']['topicToRender']}
    assert topics <= set(published), topics - set(published)
    assert panels['3D!fmap_vpr']['topics']['/place_match']['colorField'] in REQUIRED_FIELDS

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node['first']) + leaves(
            node['second'])
    assert sorted(leaves(layout['layout'])) == sorted(panels)  # every panel is placed


def test_installed_and_documented():
    setup = (REPO / 'setup.py').read_text()
    assert "('share/' + package_name + '/integration', glob('integration/*'))" in setup
    docs = (REPO / 'docs' / 'ros_nodes.md').read_text()
    for path in (RVIZ, FOXGLOVE):
        assert f'integration/{path.name}' in docs, path.name
