"""Launch shape_estimator_node with the installed parameters file.

    ros2 launch shape_estimator shape_estimator.launch.py \
        [namespace:=cam0] [params_file:=/path/params.yaml] [keypoints:=/detector/keypoints] \
        [camera_info:=/camera/camera_info] [node_name:=shape_estimator] [respawn:=true] [log_level:=info]

``keypoints`` and ``camera_info`` remap the node's relative input topics (a relative value is
resolved in ``namespace``); its outputs are private (``<namespace>/<node_name>/poses`` ...)
and ``/diagnostics``. With ``respawn:=true`` a node that exits (a fatal error exits with code 1)
is started again after ``respawn_delay`` seconds. The node stops within about a second of
SIGINT, well inside the launch's SIGTERM/SIGKILL escalation, and takes its solver processes
with it.
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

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
    ]


def _node(context, *args, **kwargs):
    value = lambda name: LaunchConfiguration(name).perform(context)   # noqa: E731
    return [Node(
        package=PACKAGE, executable='shape_estimator_node', name=value('node_name'),
        namespace=value('namespace'), parameters=[value('params_file')],
        remappings=[('keypoints', value('keypoints')), ('camera_info', value('camera_info'))],
        arguments=['--ros-args', '--log-level', value('log_level')], output='screen',
        respawn=value('respawn').strip().lower() in TRUE, respawn_delay=float(value('respawn_delay')))]


def generate_launch_description():
    return LaunchDescription(_arguments() + [OpaqueFunction(function=_node)])
