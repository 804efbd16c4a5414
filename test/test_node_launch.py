"""launch/shape_estimator.launch.py against a small stub of ``launch`` and ``launch_ros``
(no wheel of either exists on PyPI, so ``ros2 launch`` cannot run here): the file imports,
declares its arguments with defaults, and builds the Node action with the installed params
file, namespace, remappings and respawn as given; setup.py installs it."""
import importlib.util
import sys
import types
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
LAUNCH_FILE = REPO / 'launch' / 'shape_estimator.launch.py'


class _Recorded:
    def __init__(self, *args, **kwargs):
        self.args, self.kwargs = args, kwargs


class LaunchConfiguration:
    def __init__(self, name, default=None):
        self.name, self.default = name, default

    def perform(self, context):
        return context.launch_configurations.get(self.name, self.default)


class Context:
    def __init__(self, values):
        self.launch_configurations = dict(values)


@pytest.fixture
def launch_file(monkeypatch):
    """The launch module imported with stubs of launch, launch.actions, launch.substitutions,
    launch_ros and launch_ros.actions (only what a launch file touches)."""
    modules = {name: types.ModuleType(name) for name in
               ('launch', 'launch.actions', 'launch.substitutions', 'launch_ros', 'launch_ros.actions')}
    modules['launch'].LaunchDescription = type('LaunchDescription', (_Recorded,), {})
    modules['launch.actions'].DeclareLaunchArgument = type('DeclareLaunchArgument', (_Recorded,), {})
    modules['launch.actions'].OpaqueFunction = type('OpaqueFunction', (_Recorded,), {})
    modules['launch.substitutions'].LaunchConfiguration = LaunchConfiguration
    modules['launch_ros.actions'].Node = type('Node', (_Recorded,), {})
    for name, module in modules.items():
        monkeypatch.setitem(sys.modules, name, module)
    spec = importlib.util.spec_from_file_location('shape_estimator_launch', LAUNCH_FILE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def arguments_and_function(description):
    entities, = description.args
    arguments = {a.args[0]: a.kwargs['default_value'] for a in entities if type(a).__name__ == 'DeclareLaunchArgument'}
    function, = [e.kwargs['function'] for e in entities if type(e).__name__ == 'OpaqueFunction']
    return arguments, function


def test_defaults_give_the_node_with_the_installed_params_file(launch_file):
    arguments, function = arguments_and_function(launch_file.generate_launch_description())
    assert set(arguments) >= {'namespace', 'params_file', 'keypoints', 'camera_info', 'node_name', 'respawn'}
    assert arguments['params_file'].endswith('share/shape_estimator/config/params.yaml')
    assert Path(arguments['params_file']).is_file(), 'make setup installs config/params.yaml'
    node, = function(Context(arguments))
    kwargs = node.kwargs
    assert (kwargs['package'], kwargs['executable'], kwargs['name']) == ('shape_estimator', 'shape_estimator_node',
                                                                         'shape_estimator')
    assert kwargs['namespace'] == '' and kwargs['parameters'] == [arguments['params_file']]
    assert kwargs['remappings'] == [('keypoints', 'keypoints'), ('camera_info', 'camera_info')]
    assert kwargs['respawn'] is False


def test_arguments_reach_the_node(launch_file):
    arguments, function = arguments_and_function(launch_file.generate_launch_description())
    arguments.update(namespace='cam0', params_file='/etc/my_params.yaml', keypoints='/detector/keypoints',
                     camera_info='/camera/camera_info', respawn='true', respawn_delay='3', log_level='debug')
    node, = function(Context(arguments))
    kwargs = node.kwargs
    assert kwargs['namespace'] == 'cam0' and kwargs['parameters'] == ['/etc/my_params.yaml']
    assert kwargs['remappings'] == [('keypoints', '/detector/keypoints'), ('camera_info', '/camera/camera_info')]
    assert kwargs['respawn'] is True and kwargs['respawn_delay'] == 3.0
    assert kwargs['arguments'] == ['--ros-args', '--log-level', 'debug']


def test_setup_installs_the_launch_file():
    text = (REPO / 'setup.py').read_text()
    assert "'/launch', sorted(glob('launch/*.launch.py'))" in text
    installed = Path(sys.prefix) / 'share' / 'shape_estimator' / 'launch' / LAUNCH_FILE.name
    assert installed.is_file(), f'{installed}: run make setup'
