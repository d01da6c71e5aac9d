"""A number sent as a string (``ros2 param set NODE ts_s 1e-6``: YAML reads 1e-6 as a string)
on a double parameter: the nodes' pre-set callback (``NumericStrings``) makes it the double.

The node lives in ROS_DOMAIN_ID 118 (its own: test_domain_ids), discovery on LOCALHOST."""
import pytest

rclpy = pytest.importorskip('rclpy')

pytestmark = pytest.mark.ros


@pytest.fixture
def node(monkeypatch):
    monkeypatch.setenv('ROS_DOMAIN_ID', '118')
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    from rclpy.node import Node
    from virtual_cavity.ros.parameters import declare_all
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    n = Node('strings_test', context=ctx)
    declare_all(n, {'ts_s': 1e-5, 'name': 'x', 'count': 3}, lambda name: None)
    try:
        yield n
    finally:
        n.destroy_node()
        rclpy.shutdown(context=ctx)


def test_numeric_string_on_a_double_becomes_the_double(node):
    from rclpy.parameter import Parameter
    r = node.set_parameters([Parameter('ts_s', Parameter.Type.STRING, '1e-6')])
    assert r[0].successful, r[0].reason
    p = node.get_parameter('ts_s')
    assert p.type_ == Parameter.Type.DOUBLE and p.value == 1e-6


def test_other_strings_are_refused_by_type(node):
    from rclpy.parameter import Parameter
    r = node.set_parameters([Parameter('ts_s', Parameter.Type.STRING, 'fast')])
    assert not r[0].successful and 'type' in r[0].reason.lower()
    assert node.get_parameter('ts_s').value == 1e-5
    # an integer parameter is not converted (only doubles are: YAML's float form)
    r = node.set_parameters([Parameter('count', Parameter.Type.STRING, '4')])
    assert not r[0].successful
    # a string parameter keeps a numeric-looking string
    r = node.set_parameters([Parameter('name', Parameter.Type.STRING, '1e-6')])
    assert r[0].successful and node.get_parameter('name').value == '1e-6'
