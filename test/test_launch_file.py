"""launch/fmap_vpr.launch.py: what it starts exists (launch itself is not installable here).

The file is executed against recording stand-ins of ``launch``/``launch_ros``: every
``Node`` action it creates is recorded with its arguments and checked against the package
(console scripts, installed parameters files, declared parameters, topic names).
"""

import ast
import importlib.util
import sys
import types
from pathlib import Path

import pytest
import yaml

from node_testing import declared_parameters

REPO = Path(__file__).resolve().parents[1]
LAUNCH_FILE = REPO / 'launch' / 'fmap_vpr.launch.py'
PKG = 'fmap_vpr'


class Recorded:
    """A stand-in for any launch action/substitution: keeps its arguments."""

    created: list = []

    def __init__(self, *args, **kwargs):
        self.args, self.kwargs = args, kwargs
        Recorded.created.append(self)


def _stub_modules(share: Path) -> dict:
    def module(name, **attrs):
        m = types.ModuleType(name)
        m.__dict__.update(attrs)
        return m

    classes = {n: type(n, (Recorded,), {}) for n in (
        'LaunchDescription', 'DeclareLaunchArgument', 'IfCondition', 'LaunchConfiguration',
        'PythonExpression', 'Node')}
    return {
        'launch': module('launch', LaunchDescription=classes['LaunchDescription']),
        'launch.actions': module('launch.actions',
                                 DeclareLaunchArgument=classes['DeclareLaunchArgument']),
        'launch.conditions': module('launch.conditions', IfCondition=classes['IfCondition']),
        'launch.substitutions': module('launch.substitutions',
                                       LaunchConfiguration=classes['LaunchConfiguration'],
                                       PythonExpression=classes['PythonExpression']),
        'launch_ros': module('launch_ros'),
        'launch_ros.actions': module('launch_ros.actions', Node=classes['Node']),
        'ament_index_python': module('ament_index_python'),
        'ament_index_python.packages': module(
            'ament_index_python.packages', get_package_share_directory=lambda pkg: str(share)),
    }


@pytest.fixture
def description(monkeypatch, tmp_path):
    for name, mod in _stub_modules(tmp_path / 'share' / 'fmap_vpr').items():
        monkeypatch.setitem(sys.modules, name, mod)
    Recorded.created = []
    spec = importlib.util.spec_from_file_location('fmap_vpr_launch', LAUNCH_FILE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.generate_launch_description()


def _console_scripts() -> set:
    tree = ast.parse((REPO / 'setup.py').read_text())
    scripts = next(n for n in ast.walk(tree) if isinstance(n, ast.Dict)
                   and any(isinstance(k, ast.Constant) and k.value == 'console_scripts'
                           for k in n.keys))
    entries = ast.literal_eval(scripts.values[0])
    return {e.split('=')[0].strip() for e in entries}


def test_launch_file_starts_installed_executables_with_real_parameters(description):
    (actions,) = description.args
    from fmap_vpr.ros.launcher import NODE_MODULES
    nodes = [a for a in actions if type(a).__name__ == 'Node' and a.kwargs['package'] == PKG]
    arguments = {a.args[0]: a.kwargs for a in actions
                 if type(a).__name__ == 'DeclareLaunchArgument'}
    # every node of the package's node table, each by its console script
    assert [n.kwargs['executable'] for n in nodes] == list(NODE_MODULES)
    assert {n.kwargs['executable'] for n in nodes} <= _console_scripts()
    assert all(n.kwargs['package'] == 'fmap_vpr' for n in nodes)
    # the default parameters file is one the package installs (setup.py: config/*.yaml)
    default = Path(arguments['config']['default_value'])
    assert default.name == 'default.yaml' and (REPO / 'config' / default.name).is_file()
    assert default.parent.name == 'config'
    # every parameter it sets is one both nodes declare
    from fmap_vpr.ros import calibration_node, recognition_node
    for node in nodes:
        _, overrides = node.kwargs['parameters']
        module = importlib.import_module(NODE_MODULES[node.kwargs['executable']])
        declared = _declared(module)
        assert set(overrides) <= declared, set(overrides) - declared
        # remapped names are topics the node subscribes to (the camera via ros/images.py,
        # the position source by its parameter's default)
        source = Path(module.__file__).read_text() + ''.join(
            (REPO / 'fmap_vpr' / 'ros' / name).read_text()
            for name in ('images.py', 'node_parameters.py'))
        for topic, target in node.kwargs['remappings']:
            assert f"'{topic}'" in source, topic
            assert type(target).__name__ == 'LaunchConfiguration' and target.args[0] in arguments
    # every LaunchConfiguration it reads is declared
    used = {r.args[0] for r in Recorded.created if type(r).__name__ == 'LaunchConfiguration'}
    assert used <= set(arguments), used - set(arguments)
    # the default config's parameters are all declared by a node that reads it (the
    # mapping node, for a teach run, too)
    from fmap_vpr.ros import mapping_node
    data = yaml.safe_load((REPO / 'config' / 'default.yaml').read_text())
    given = set(data['/**']['ros__parameters'])
    assert given <= (_declared(calibration_node) | _declared(recognition_node)
                     | _declared(mapping_node))


def _value(expression, values: dict) -> object:
    """Evaluate a recorded PythonExpression with launch arguments ``values``."""
    text = ''.join(p if isinstance(p, str) else values[p.args[0]] for p in expression.args[0])
    return eval(text)


def test_the_nodes_argument_starts_any_node_of_the_table(description):
    (actions,) = description.args
    nodes = {a.kwargs['executable']: a.kwargs['condition'].args[0] for a in actions
             if type(a).__name__ == 'Node' and a.kwargs['package'] == PKG}
    arguments = {a.args[0]: a.kwargs.get('default_value') for a in actions
                 if type(a).__name__ == 'DeclareLaunchArgument'}

    def started(**given) -> set:
        values = dict(arguments, **given)
        return {name for name, cond in nodes.items() if _value(cond, values)}

    assert started() == {'calibration_node', 'recognition_node'}  # the defaults
    assert started(calibrate='false') == {'recognition_node'}
    for name in nodes:  # each node alone
        assert started(nodes=name) == {name}
    assert started(nodes=' recognition_node , calibration_node') == {
        'calibration_node', 'recognition_node'}
    assert started(nodes=','.join(nodes)) == set(nodes)
    assert started(nodes='recognition') == set()  # names, not prefixes


def test_static_map_transform_argument(description):
    (actions,) = description.args
    (tf,) = [a for a in actions if type(a).__name__ == 'Node'
             and a.kwargs['package'] == 'tf2_ros']
    assert tf.kwargs['executable'] == 'static_transform_publisher'
    assert tf.kwargs['condition'].args[0].args[0] == 'map_transform'
    args = tf.kwargs['arguments']
    pairs = dict(zip(args[::2], args[1::2]))
    assert pairs['--frame-id'] == 'map'
    named = {k: v.args[0] for k, v in pairs.items() if not isinstance(v, str)}
    assert named == {'--x': 'map_x', '--y': 'map_y', '--z': 'map_z', '--yaw': 'map_yaw',
                     '--child-frame-id': 'map_frame'}
    arguments = {a.args[0]: a.kwargs.get('default_value') for a in actions
                 if type(a).__name__ == 'DeclareLaunchArgument'}
    assert arguments['map_transform'] == 'false'
    from fmap_vpr.ros.node_parameters import MAP_FRAME_DEFAULT
    assert arguments['map_frame'] == MAP_FRAME_DEFAULT


def test_managed_argument_reaches_the_nodes(description):
    (actions,) = description.args
    node = next(a for a in actions if type(a).__name__ == 'Node')
    (expression,) = node.kwargs['arguments']
    parts = expression.args[0]
    text = ''.join(p if isinstance(p, str) else 'true' for p in parts)
    assert eval(text) == '--managed'  # the launch file's own expression
    text = ''.join(p if isinstance(p, str) else 'false' for p in parts)
    assert eval(text) == ''  # run_node ignores the empty argument


def _declared(module) -> set:
    """Return the parameters the managed node class of node ``module`` declares."""
    (managed,) = [v for k, v in vars(module).items() if k.startswith('Managed')
                  and k.endswith('Node') and v.__module__ == module.__name__]
    return declared_parameters(managed)
