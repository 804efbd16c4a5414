"""Launch shape_estimator_node (or, with ``managed:=true``, the lifecycle node) with the
installed parameters file.

    ros2 launch shape_estimator shape_estimator.launch.py \
        [namespace:=cam0] [params_file:=/path/params.yaml] [keypoints:=/detector/keypoints] \
        [camera_info:=/camera/camera_info] [node_name:=shape_estimator] [respawn:=true] [log_level:=info] \
        [managed:=true [autostart:=true]]

``keypoints`` and ``camera_info`` remap the node's relative input topics (a relative value is
resolved in ``namespace``); its outputs are private (``<namespace>/<node_name>/poses`` ...)
and ``/diagnostics``. With ``respawn:=true`` a node that exits (a fatal error exits with code 1)
is started again after ``respawn_delay`` seconds. The node stops within about a second of
SIGINT, well inside the launch's SIGTERM/SIGKILL escalation, and takes its solver processes
with it.

``managed:=true`` starts ``shape_estimator_lifecycle_node`` as a launch_ros LifecycleNode: it
comes up unconfigured and waits for a lifecycle manager (Nav2's lifecycle_manager, or
``ros2 lifecycle set``); with ``autostart:=true`` this launch configures it when its process
starts and activates it once configured (a failed configure leaves it unconfigured, logged).
See docs/lifecycle.md.
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, EmitEvent, OpaqueFunction, RegisterEventHandler
from launch.event_handlers import OnProcessStart
from launch.events import matches_action
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import LifecycleNode, Node
from launch_ros.event_handlers import OnStateTransition
from launch_ros.events.lifecycle import ChangeState
from lifecycle_msgs.msg import Transition

PACKAGE = 'shape_estimator'
TRUE = ('true', '1', 'yes', 'on')


def _arguments():
    params = os.path.join(get_package_share_directory(PACKAGE), 'config', 'params.yaml')
    return [
        DeclareLaunchArgument('namespace', default_value='', description='Namespace of the node and its topics.'),
        DeclareLaunchArgument('node_name', default_value=PACKAGE, description='Name of the node.'),
        DeclareLaunchArgument('params_file', default_value=params,
                              description='Parameters file (ros__parameters); default: the installed config/params.yaml.'),
        DeclareLaunchArgument('keypoints', default_value='keypoints', description='Keypoint input topic.'),
        DeclareLaunchArgument('camera_info', default_value='camera_info',
                              description='CameraInfo topic (used with use_camera_info: true).'),
        DeclareLaunchArgument('respawn', default_value='false', description='Start the node again when it exits.'),
        DeclareLaunchArgument('respawn_delay', default_value='2.0', description='Seconds before a respawn.'),
        DeclareLaunchArgument('log_level', default_value='info', description='Log level of the node.'),
        DeclareLaunchArgument('managed', default_value='false',
                              description='Start the lifecycle node (shape_estimator_lifecycle_node), unconfigured.'),
        DeclareLaunchArgument('autostart', default_value='false',
                              description='With managed:=true: configure, then activate the node once started.'),
    ]


def _transition(node, transition_id):
    return EmitEvent(event=ChangeState(lifecycle_node_matcher=matches_action(node), transition_id=transition_id))


def _node(context, *args, **kwargs):
    value = lambda name: LaunchConfiguration(name).perform(context)   # noqa: E731
    flag = lambda name: value(name).strip().lower() in TRUE             # noqa: E731
    options = dict(
        package=PACKAGE, name=value('node_name'),
        namespace=value('namespace'), parameters=[value('params_file')],
        remappings=[('keypoints', value('keypoints')), ('camera_info', value('camera_info'))],
        arguments=['--ros-args', '--log-level', value('log_level')], output='screen',
        respawn=flag('respawn'), respawn_delay=float(value('respawn_delay')))
    if not flag('managed'):
        return [Node(executable='shape_estimator_node', **options)]
    node = LifecycleNode(executable='shape_estimator_lifecycle_node', **options)
    if not flag('autostart'):
        return [node]
    # configure at every start of the process (a respawned node starts unconfigured), and
    # activate after a configure only: a deactivate by the manager is not undone.
    return [
        node,
        RegisterEventHandler(OnProcessStart(target_action=node,
                                            on_start=[_transition(node, Transition.TRANSITION_CONFIGURE)])),
        RegisterEventHandler(OnStateTransition(target_lifecycle_node=node, start_state='configuring',
                                               goal_state='inactive',
                                               entities=[_transition(node, Transition.TRANSITION_ACTIVATE)])),
    ]


def generate_launch_description():
    return LaunchDescription(_arguments() + [OpaqueFunction(function=_node)])
