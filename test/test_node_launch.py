"""launch/shape_estimator.launch.py against a small stub of ``launch`` and ``launch_ros``
(no wheel of either exists on PyPI, so ``ros2 launch`` cannot run here): the file imports,
declares its arguments with defaults, and builds the Node action with the installed params
file, namespace, remappings and respawn as given; with ``managed:=true`` a LifecycleNode of
the lifecycle entry point, which ``autostart:=true`` configures when its process starts and
activates after a configure (lifecycle_msgs is the real package); setup.py installs the file
and both entry points."""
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
               ('launch', 'launch.actions', 'launch.substitutions', 'launch.events', 'launch.event_handlers',
                'launch_ros', 'launch_ros.actions', 'launch_ros.events', 'launch_ros.events.lifecycle',
                'launch_ros.event_handlers')}
    recorded = {'launch': ['LaunchDescription'],
                'launch.actions': ['DeclareLaunchArgument', 'OpaqueFunction', 'EmitEvent', 'RegisterEventHandler'],
                'launch.event_handlers': ['OnProcessStart'],
                'launch_ros.actions': ['Node', 'LifecycleNode'],
                'launch_ros.events.lifecycle': ['ChangeState'],
                'launch_ros.event_handlers': ['OnStateTransition']}
    for module, names in recorded.items():
        for name in names:
            setattr(modules[module], name, type(name, (_Recorded,), {}))
    modules['launch.events'].matches_action = lambda action: ('matches_action', action)
    modules['launch.substitutions'].LaunchConfiguration = LaunchConfiguration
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


def test_managed_gives_the_lifecycle_node_unconfigured(launch_file):
    arguments, function = arguments_and_function(launch_file.generate_launch_description())
    assert arguments['managed'] == 'false' and arguments['autostart'] == 'false'
    arguments.update(managed='true', namespace='cam0', keypoints='/detector/keypoints', respawn='true')
    node, = function(Context(arguments))          # no transition: a lifecycle manager drives it
    kwargs = node.kwargs
    assert type(node).__name__ == 'LifecycleNode'
    assert (kwargs['package'], kwargs['executable'], kwargs['name'], kwargs['namespace']) == (
        'shape_estimator', 'shape_estimator_lifecycle_node', 'shape_estimator', 'cam0')
    assert kwargs['parameters'] == [arguments['params_file']] and kwargs['respawn'] is True
    assert kwargs['remappings'] == [('keypoints', '/detector/keypoints'), ('camera_info', 'camera_info')]


def test_managed_autostart_configures_at_start_then_activates(launch_file):
    from lifecycle_msgs.msg import Transition
    arguments, function = arguments_and_function(launch_file.generate_launch_description())
    arguments.update(managed='true', autostart='true')
    node, *handlers = function(Context(arguments))
    assert type(node).__name__ == 'LifecycleNode'
    by_kind = {type(h.args[0]).__name__: h.args[0].kwargs for h in handlers
               if type(h).__name__ == 'RegisterEventHandler'}
    assert set(by_kind) == {'OnProcessStart', 'OnStateTransition'} and len(handlers) == 2

    def transition(emit):
        assert type(emit).__name__ == 'EmitEvent'
        change = emit.kwargs['event']
        assert change.kwargs['lifecycle_node_matcher'] == ('matches_action', node)
        return change.kwargs['transition_id']
    start = by_kind['OnProcessStart']
    assert start['target_action'] is node
    assert [transition(e) for e in start['on_start']] == [Transition.TRANSITION_CONFIGURE]
    configured = by_kind['OnStateTransition']
    assert configured['target_lifecycle_node'] is node
    # only after a configure: a deactivate (deactivating -> inactive) is not undone
    assert (configured['start_state'], configured['goal_state']) == ('configuring', 'inactive')
    assert [transition(e) for e in configured['entities']] == [Transition.TRANSITION_ACTIVATE]


def test_setup_installs_the_launch_file_and_both_entry_points():
    text = (REPO / 'setup.py').read_text()
    assert "'/launch', sorted(glob('launch/*.launch.py'))" in text
    installed = Path(sys.prefix) / 'share' / 'shape_estimator' / 'launch' / LAUNCH_FILE.name
    assert installed.is_file(), f'{installed}: run make setup'
    assert installed.read_text() == LAUNCH_FILE.read_text(), f'{installed}: run make setup'
    assert "'shape_estimator_node = shape_estimator.node:main'" in text
    assert "'shape_estimator_lifecycle_node = shape_estimator.node:lifecycle_main'" in text
    for script in ('shape_estimator_node', 'shape_estimator_lifecycle_node'):
        assert (Path(sys.executable).parent / script).exists(), f'{script}: run make setup'
