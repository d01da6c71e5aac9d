"""The nodes' parameters as ROS 2 parameters: declared with their values, described, guarded.

Every parameter a node uses is declared with the value it uses (the defaults of
``virtual_cavity.model.params`` for what the parameter files leave out: ``ros2 param get
/tuner_node kp`` answers 0.55 under ``--params-file plant.yaml --params-file scenario5.yaml``)
and a ``ParameterDescriptor``: the meaning and the unit in ``description``, the range in
``floating_point_range`` / ``integer_range`` and in ``additional_constraints`` with what a set
does (``virtual_cavity.sim.param_info``).  ``ros2 param set`` is never accepted and ignored:
a live parameter (a controller's gains and set point) is validated with the whole scenario and
handed to the node, which applies it at its next step; any other is refused with the reason.
"""
from __future__ import annotations

import math
from typing import Any
from collections.abc import Callable, Mapping

from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                SetParametersResult)
from rclpy.exceptions import InvalidParameterValueException, ParameterException
from rclpy.node import Node
from rclpy.parameter import Parameter

from virtual_cavity.sim.config import to_sections
from virtual_cavity.sim.param_info import ParamInfo

#: an int range without a bound on that side
_INT_MIN, _INT_MAX = -2 ** 63, 2 ** 63 - 1


def flatten(d: Mapping[str, Any], prefix: str = '') -> dict[str, Any]:
    """Nested mappings -> {dotted name: value}."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        name = f'{prefix}{k}'
        if isinstance(v, Mapping):
            out.update(flatten(v, name + '.'))
        else:
            out[name] = v
    return out


def scenario_values(sc, section: str) -> dict[str, Any]:
    """The parameters a node of ``section`` ('/**' for the cavity node, 'llrf_node',
    'tuner_node') uses, as {dotted name: value} of the resolved scenario ``sc``."""
    sections = to_sections(sc)
    values = flatten(sections['/**']['ros__parameters'])
    values.pop('use_sim_time', None)          # rclpy's own parameter
    if section != '/**':
        values.update(flatten(sections[section]['ros__parameters']))
    return values


def descriptor(name: str, value: Any, pinfo: ParamInfo | None) -> ParameterDescriptor:
    """The descriptor of parameter ``name`` whose value is ``value``."""
    d = ParameterDescriptor(name=name)
    if pinfo is None:
        d.description = name
        return d
    unit = '' if pinfo.unit == '-' else f' [{pinfo.unit}]'
    d.description = f'{pinfo.text}{unit}'
    rng = pinfo.range_text()
    what = ('set during a run: applied at the next step, recorded in the bag' if pinfo.live else
            'fixed for the run: what the node built at start depends on it (a set is refused)')
    d.additional_constraints = (f'{rng}; ' if rng else '') + what
    if isinstance(value, bool):
        return d
    if isinstance(value, float) and (pinfo.lo is not None or pinfo.hi is not None):
        d.floating_point_range = [FloatingPointRange(
            from_value=-math.inf if pinfo.lo is None else float(pinfo.lo),
            to_value=math.inf if pinfo.hi is None else float(pinfo.hi), step=0.0)]
    elif isinstance(value, int) and (pinfo.lo is not None or pinfo.hi is not None):
        d.integer_range = [IntegerRange(
            from_value=_INT_MIN if pinfo.lo is None else int(math.ceil(pinfo.lo)),
            to_value=_INT_MAX if pinfo.hi is None else int(math.floor(pinfo.hi)), step=0)]
    return d


def _parameter(name: str, value: Any) -> Parameter:
    if isinstance(value, list) and not value:          # keep the type of an empty list
        return Parameter(name, Parameter.Type.STRING_ARRAY, [])
    if isinstance(value, list) and all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                       for v in value) and any(isinstance(v, float) for v in value):
        value = [float(v) for v in value]
    return Parameter(name, value=value)


def declare_all(node: Node, values: Mapping[str, Any],
                infos: Callable[[str], ParamInfo | None], error_cls=ValueError) -> None:
    """Declare every parameter of ``values`` on ``node`` with its value and descriptor.

    A parameter already declared from the node's overrides (``--params-file``, ``-p``) is
    declared again with the value the node uses (typed as it is used: a float given as 2 is
    2.0).  A value outside its descriptor's range is ``error_cls`` naming the parameter.
    """
    for name, value in values.items():
        p = _parameter(name, value)
        if node.has_parameter(name):
            node.undeclare_parameter(name)
        try:
            node.declare_parameter(name, p.value, descriptor(name, p.value, infos(name)),
                                   ignore_override=True)
        except (InvalidParameterValueException, ParameterException, TypeError) as e:
            raise error_cls(f'parameter {name!r} = {value!r}: {e}') from None
    if not getattr(node, '_vcav_numeric_strings', False):
        node.add_pre_set_parameters_callback(NumericStrings(node))
        node._vcav_numeric_strings = True


#: the note on a number ros2cli sent as a string (its YAML parser reads 1e-6 as a string)
YAML_FLOAT_NOTE = 'write 1.0e-6 (YAML reads 1e-6 as a string)'


class NumericStrings:
    """The pre-set-parameters callback of a node: a string that reads as a number, set on a
    double parameter, becomes that double (with a warning).

    ``ros2 param set /cavity_node ts_s 1e-6`` sends the string '1e-6' (YAML 1.1 reads a float
    only with a dot: 1.0e-6), and rclpy refuses a type mismatch before the on-set callbacks
    (``SetGuard``) see it ("Wrong parameter type, expected 'Type.DOUBLE' got
    'Type.STRING'"); this callback, which rclpy calls before that check, gives the set the
    type it meant, so that ``SetGuard`` then accepts or refuses it on its merits.  Any other
    string on a double parameter is left for rclpy to refuse.
    """

    def __init__(self, node: Node):
        self.node = node

    def __call__(self, params: list) -> list:
        out = []
        for p in params:
            if (p.type_ == Parameter.Type.STRING and self.node.has_parameter(p.name)
                    and self.node.get_parameter(p.name).type_ == Parameter.Type.DOUBLE):
                try:
                    v = float(p.value)
                except ValueError:
                    out.append(p)
                    continue
                self.node.get_logger().warning(
                    f'{p.name}: the string {p.value!r} taken as the double {v!r}; '
                    f'{YAML_FLOAT_NOTE}')
                p = Parameter(p.name, Parameter.Type.DOUBLE, v)
            out.append(p)
        return out


#: what a node builds from its parameters at start (for the reason of a refused set)
_BUILT = {'cavity_node': 'plant', 'player_node': 'replay', 'recorder_node': 'recording'}


class SetGuard:
    """The on-set-parameters callback of a node: refuses every parameter of ``fixed`` with the
    reason, hands the live ones to ``apply`` (which returns '' to accept, else the reason)."""

    def __init__(self, node_name: str, fixed, live, apply: Callable[[list], str] | None = None,
                 how_to_change: str = '', unused: Mapping[str, str] | None = None):
        self.node_name = node_name
        self.fixed = set(fixed)
        self.live = set(live)
        self.apply = apply
        self.how_to_change = how_to_change
        #: {name: why}: parameters that are live elsewhere but not used here
        self.unused = dict(unused or {})

    def __call__(self, params: list) -> SetParametersResult:
        for p in params:
            if p.name in self.unused:
                return SetParametersResult(
                    successful=False,
                    reason=(f'{p.name} is {self.unused[p.name]}: a set would change nothing; '
                            f'live on this node: {", ".join(sorted(self.live)) or "none"}'))
            if p.name in self.fixed:
                live = (f'; live on this node: {", ".join(sorted(self.live))}'
                        if self.live else '')
                return SetParametersResult(
                    successful=False,
                    reason=(f'{p.name} is fixed for the run: {self.node_name} built its '
                            f'{_BUILT.get(self.node_name, "controller")} and run from it at '
                            f'start; {self.how_to_change}{live}'))
        live = [p for p in params if p.name in self.live]
        if live and self.apply is not None:
            why = self.apply(live)
            if why:
                return SetParametersResult(successful=False, reason=why)
        return SetParametersResult(successful=True)
