"""Start fmap_vpr's nodes with one parameters file, and the map -> vpr_map transform.

Needs a full ROS 2 install (``launch`` and ``launch_ros``)::

    ros2 launch fmap_vpr fmap_vpr.launch.py config:=/path/to/robot.yaml \
        reference_db:=/path/to/reference.npz image:=/camera/image_raw

Arguments: ``config`` (a parameters file; default: the package's ``config/default.yaml``),
``reference_db`` (overrides the file's), ``image`` (the camera topic every node reads),
``position`` (the pose/GPS topic of the nodes that read one), ``namespace`` (e.g. one per
camera), ``nodes`` (comma-separated, any of the package's nodes:
:data:`fmap_vpr.ros.launcher.NODE_MODULES`; default the calibration and recognition
nodes), ``calibrate`` (``false`` = no calibration node, e.g. with a saved ``mask_file``),
``managed`` (``true`` = lifecycle nodes, to be configured/activated by a lifecycle manager,
e.g. nav2's with ``bond_timeout: 0.0``: docs/ros_nodes.md) and ``map_transform`` (``true``
= publish the static transform ``map`` -> ``map_frame`` (default ``vpr_map``, the
recognition node's ``map_frame``) at ``map_x``, ``map_y``, ``map_z`` (m) and ``map_yaw``
(rad), with tf2_ros' static_transform_publisher). The nodes apply fmap_vpr's Fast DDS
shared-memory profile themselves unless you configured Fast DDS.
"""

from pathlib import Path

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration, PythonExpression
from launch_ros.actions import Node

PACKAGE = 'fmap_vpr'
#: Started unless ``nodes`` says otherwise.
DEFAULT_NODES = 'calibration_node,recognition_node'


def node_names() -> list[str]:
    """Return the package's node executables (its node table; a new node is one entry)."""
    from fmap_vpr.ros.launcher import NODE_MODULES
    return list(NODE_MODULES)


def generate_launch_description() -> LaunchDescription:
    """Return the launch description: the chosen nodes and the optional static transform."""
    default_config = str(Path(get_package_share_directory(PACKAGE)) / 'config' / 'default.yaml')
    config = LaunchConfiguration('config')
    namespace = LaunchConfiguration('namespace')
    managed = LaunchConfiguration('managed')
    nodes = LaunchConfiguration('nodes')
    # --managed before --ros-args selects the lifecycle variant of each node
    node_arguments = [PythonExpression(["'--managed' if '", managed, "' == 'true' else ''"])]
    overrides = {'reference_db': LaunchConfiguration('reference_db')}
    remap_image = [('image', LaunchConfiguration('image'))]
    actions = [
        DeclareLaunchArgument('config', default_value=default_config,
                              description='parameters file of the nodes'),
        DeclareLaunchArgument('reference_db', description='reference database (.npz)'),
        DeclareLaunchArgument('image', default_value='image', description='camera topic'),
        DeclareLaunchArgument('position', default_value='position',
                              description='pose (PoseStamped) or GPS (NavSatFix) topic'),
        DeclareLaunchArgument('namespace', default_value='', description='node namespace'),
        DeclareLaunchArgument('nodes', default_value=DEFAULT_NODES,
                              description='comma-separated nodes to start, of: '
                                          + ', '.join(node_names())),
        DeclareLaunchArgument('calibrate', default_value='true',
                              description='start the calibration node'),
        DeclareLaunchArgument('managed', default_value='false',
                              description='lifecycle (managed) nodes'),
        DeclareLaunchArgument('map_transform', default_value='false',
                              description='publish the static transform map -> map_frame'),
        DeclareLaunchArgument('map_frame', default_value='vpr_map',
                              description='child frame of the transform: the recognition '
                                          'node\'s map_frame'),
        DeclareLaunchArgument('map_x', default_value='0.0', description='x (m) in map'),
        DeclareLaunchArgument('map_y', default_value='0.0', description='y (m) in map'),
        DeclareLaunchArgument('map_z', default_value='0.0', description='z (m) in map'),
        DeclareLaunchArgument('map_yaw', default_value='0.0', description='yaw (rad) in map'),
    ]
    for name in node_names():
        wanted = ["'", name, "' in [n.strip() for n in '", nodes, "'.split(',')]"]
        if name == 'calibration_node':
            wanted += [" and '", LaunchConfiguration('calibrate'), "' == 'true'"]
        remaps = list(remap_image)
        if name != 'recognition_node':  # the others may read positions
            remaps.append(('position', LaunchConfiguration('position')))
        # mapping_node writes output_db: it reads no reference_db
        given = overrides if name != 'mapping_node' else {}
        actions.append(Node(package=PACKAGE, executable=name, name=name, namespace=namespace,
                            parameters=[config, given], arguments=node_arguments,
                            remappings=remaps, condition=IfCondition(PythonExpression(wanted)),
                            output='screen'))
    actions.append(Node(
        package='tf2_ros', executable='static_transform_publisher',
        name='map_to_vpr_map', namespace=namespace,
        arguments=['--x', LaunchConfiguration('map_x'), '--y', LaunchConfiguration('map_y'),
                   '--z', LaunchConfiguration('map_z'), '--yaw', LaunchConfiguration('map_yaw'),
                   '--frame-id', 'map', '--child-frame-id', LaunchConfiguration('map_frame')],
        condition=IfCondition(LaunchConfiguration('map_transform')), output='screen'))
    return LaunchDescription(actions)
