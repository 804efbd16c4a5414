"""package.xml resolves with rosdep (issue 15, defect 8): every dependency key is a ROS 2
package, a key of rosdep's own database, or a key of the rosdep file this package ships
(rosdep/shape_estimator.yaml, for the pip packages that rosdep's database lacks); and every
third-party module the installed code imports is declared.

Where the list of rosdep keys below came from: rosdep's database is the YAML files of the
ros/rosdistro repository; Python keys live in rosdep/python.yaml. The keys were read from that
file as stored at commit 000730dc5f916eb05b15d3f183bd1c17bf1b4722 (2026): python3-numpy,
python3-scipy, python3-yaml, python3-opencv, python3-matplotlib, python3-pytest exist (apt
packages); python3-cvxpy-pip exists (an alias of python-cvxpy-pip: pip package cvxpy). No key
exists for scs, highspy, clarabel or rosbags (looked for python3-scs*, python3-highspy*,
python3-clarabel*, python3-rosbags*: absent), so the package ships them in its own file. A key
added to package.xml must be checked against rosdistro first and added here.
"""
import ast
import importlib.util
import sys
import xml.etree.ElementTree as ElementTree
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parent.parent
# From ros/rosdistro rosdep/python.yaml (see the module docstring), only the keys relevant here.
ROSDEP_PYTHON_KEYS = {'python3-numpy', 'python3-scipy', 'python3-yaml', 'python3-opencv', 'python3-matplotlib',
                      'python3-pytest', 'python3-cvxpy-pip', 'python3-setuptools'}
# Keys that do not exist in rosdep's database (the cause of the defect); never to be used.
NOT_IN_ROSDEP = {'python3-scs-pip', 'python3-highspy-pip', 'python3-clarabel-pip', 'python3-rosbags-pip'}
# ROS 2 Jazzy packages (resolved by rosdep through the rosdistro jazzy distribution file).
ROS_PACKAGES = {'rclpy', 'rcl_interfaces', 'builtin_interfaces', 'std_msgs', 'geometry_msgs', 'sensor_msgs',
                'diagnostic_msgs', 'visualization_msgs', 'ament_index_python', 'launch', 'launch_ros'}
# Third-party top-level modules of the installed code -> the key that provides them.
MODULE_KEYS = {'numpy': 'python3-numpy', 'scipy': 'python3-scipy', 'yaml': 'python3-yaml', 'cv2': 'python3-opencv',
               'matplotlib': 'python3-matplotlib', 'scs': 'python3-scs-pip', 'highspy': 'python3-highspy-pip',
               'clarabel': 'python3-clarabel-pip', 'rosbags': 'python3-rosbags-pip'}
DEPEND_TAGS = ('depend', 'exec_depend', 'build_depend', 'build_export_depend', 'test_depend', 'buildtool_depend')


def package_keys(path=REPO / 'package.xml') -> dict:
    root = ElementTree.parse(path).getroot()
    return {tag: [element.text.strip() for element in root.findall(tag)] for tag in DEPEND_TAGS}


def shipped_rosdep_keys() -> dict:
    return yaml.safe_load((REPO / 'rosdep' / 'shape_estimator.yaml').read_text())


def workspace_packages() -> set:
    """Other packages of this repository (e.g. shape_estimator_msgs), found by rosdep --from-paths."""
    names = set()
    for path in REPO.glob('*/package.xml'):
        names.add(ElementTree.parse(path).getroot().findtext('name').strip())
    return names


def test_every_key_resolves():
    shipped = shipped_rosdep_keys()
    known = ROSDEP_PYTHON_KEYS | ROS_PACKAGES | set(shipped) | workspace_packages()
    keys = [key for tag_keys in package_keys().values() for key in tag_keys]
    unknown = [key for key in keys if key not in known]
    assert not unknown, f'rosdep cannot resolve {unknown}'
    assert not NOT_IN_ROSDEP & ROSDEP_PYTHON_KEYS
    # The shipped keys are not in rosdep's database and each installs one pip package.
    for key, rule in shipped.items():
        assert key not in ROSDEP_PYTHON_KEYS, key
        for platform in ('debian', 'ubuntu', 'fedora'):
            assert rule[platform]['pip']['packages'], (key, platform)


def test_every_imported_third_party_module_is_declared():
    declared = set(package_keys()['exec_depend']) | set(package_keys()['depend'])
    imported = set()
    for directory in ('shape_estimator', 'msg_adapters'):
        for source in (REPO / directory).rglob('*.py'):
            for node in ast.walk(ast.parse(source.read_text())):
                if isinstance(node, ast.Import):
                    imported |= {alias.name.split('.')[0] for alias in node.names}
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    imported.add(node.module.split('.')[0])
    third_party = {name for name in imported if name not in sys.stdlib_module_names
                   and name not in ('shape_estimator', 'msg_adapters', 'shape_estimator_msgs')}
    ros_modules = {name for name in third_party if name in ROS_PACKAGES or name.endswith('_msgs')
                   or name.endswith('_interfaces')}
    missing_map = third_party - ros_modules - set(MODULE_KEYS)
    assert not missing_map, f'imported but not mapped to a rosdep key in this test: {missing_map}'
    undeclared = {MODULE_KEYS[name] for name in third_party - ros_modules if MODULE_KEYS[name] not in declared}
    undeclared |= {name for name in ros_modules if name in ROS_PACKAGES and name not in declared}
    assert not undeclared, f'imported but not in package.xml: {undeclared}'


# No wheel exists for these (ros2 launch needs a ROS install); the launch file's test stubs them.
NO_WHEEL = {'launch', 'launch_ros'}


def test_the_ros_packages_depended_on_are_importable_here():
    for key in package_keys()['exec_depend']:
        if key in ROS_PACKAGES - NO_WHEEL:
            assert importlib.util.find_spec(key) is not None, key


def test_a_colcon_install_puts_the_tools_where_ros2_run_and_path_find_them():
    """setup.cfg installs the console scripts to lib/shape_estimator (ros2 run); colcon.pkg
    registers hooks, installed by setup.py, that put that directory on PATH when the workspace
    is sourced (checked here by hand with colcon 0.x: `. install/setup.bash; command -v shape-eval`)."""
    import configparser
    import json
    config = configparser.ConfigParser()
    config.read(REPO / 'setup.cfg')
    assert config['install']['install_scripts'] == '$base/lib/shape_estimator'
    hooks = json.loads((REPO / 'colcon.pkg').read_text())['hooks']
    setup = (REPO / 'setup.py').read_text()
    assert "'/hook', sorted(glob('hook/shape_estimator_cli.*'))" in setup
    for hook in hooks:
        assert hook.startswith('share/shape_estimator/hook/')
        text = (REPO / 'hook' / Path(hook).name).read_text()
        assert 'PATH' in text and 'lib/shape_estimator' in text, hook
