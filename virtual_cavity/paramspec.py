"""The one declaration of a parameter's facts: its unit, its physical range, its meaning, whether
a node applies it during a run (live) and which choices of its section use it.

A parameter is a dataclass field declared with :func:`param`; its choices (a string out of a
fixed set) are its ``typing.Literal`` annotation::

    @dataclass
    class PiezoParams:
        delay_s: float = param(114e-6, 's', 0.0, 0.01, 'transport delay of the piezo actuator')

    @dataclass
    class TunerParams:
        algorithm: Literal['pi', 'adrc'] = param('pi', '-', text='tuner feedback')
        kp: float = param(0.55, 'V/Hz', 0.0, 100.0, 'PI proportional gain', live=True,
                          used=when(algorithm=('pi', 'smith_pi')))

Everything else is derived from these declarations: the validation of a value
(:mod:`virtual_cavity.sim.config`), the table of units and ranges
(:mod:`virtual_cavity.sim.param_info`, hence the ROS 2 parameter descriptors), the live
parameters of a controller node, the warning for a parameter that the chosen algorithm does not
use, and the generated table ``docs/parameters.md``.  The nodes' own runtime parameters
(:mod:`virtual_cavity.sim.node_params`) are declared so too: their defaults
(:func:`defaults`) and the check of a value (:func:`outside`) come from the declaration.
Conditions between fields (``v_min < v_max``, a delay the history can hold) stay small
explicit checks in :func:`virtual_cavity.sim.config.validate`.

This module imports nothing of the package: every layer may declare parameters with it.
"""
from __future__ import annotations

import dataclasses
import functools
import math
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

#: the key of a field's metadata that holds its :class:`Spec`
KEY = 'vcav_spec'

#: unit symbol -> the words of an error message ("expected seconds in 0 .. 0.01")
_UNIT_WORDS = {'s': 'seconds', 'V': 'volts', 'Hz': 'hertz', 'W': 'watts', 'A': 'amperes',
               'm': 'metres', 'deg': 'degrees', 'Ohm': 'ohms', '1': 'a number'}


def num(x: float) -> str:
    """A number as a short text: 114, 0.01, 1e5, 1e-6, 4294967295 (a whole number in full)."""
    if isinstance(x, bool):
        return str(x).lower()
    if isinstance(x, int):
        return str(x)
    if not math.isfinite(x):
        return str(x)
    if x != 0 and not 1e-3 <= abs(x) < 1e5:
        mant, exp = f'{x:.5e}'.split('e')
        mant = mant.rstrip('0').rstrip('.')
        return f'{mant}e{int(exp)}'
    return f'{x:.6g}'


@dataclass(frozen=True)
class Spec:
    """The facts of one parameter (the ``metadata`` of its dataclass field).

    Attributes
    ----------
    unit : str
        SI unit ('s', 'Hz', 'V/Hz', ...), '1' for a pure number, '-' for a string or a flag.
    text : str
        One line: what it is (the ROS 2 descriptor's description, the docs' table).
    lo, hi : float or None
        Inclusive physical range (of every element of a list); None: no bound on that side.
    off : float or None
        A value outside ``lo .. hi`` that is allowed as well and means 'off', 'none' or 'derive
        it' (e.g. a bandwidth of 0 = an ideal amplifier).
    live : bool
        A controller node applies a change during a run (``ros2 param set``).
    used : tuple of dict
        Where the parameter has an effect: alternatives, each a mapping {field of the same
        dataclass: the values with which this parameter is used}; all of one alternative must
        hold.  Empty: always used.
    """
    unit: str
    text: str = ''
    lo: float | None = None
    hi: float | None = None
    off: float | None = None
    live: bool = False
    used: tuple = ()

    def admits(self, x: Any) -> bool:
        """Is the number ``x`` (or every element of the list ``x``) allowed?"""
        if isinstance(x, (list, tuple)):
            return all(self.admits(v) for v in x)
        if isinstance(x, (bool, str)) or (self.lo is None and self.hi is None):
            return True
        if self.off is not None and x == self.off:
            return True
        return ((self.lo is None or x >= self.lo) and (self.hi is None or x <= self.hi)
                and not (isinstance(x, float) and math.isnan(x)))

    def range_text(self) -> str:
        """'0 .. 0.01', '>= 1', '0 or 1e3 .. 1e9', '' (no range)."""
        if self.lo is None and self.hi is None:
            return ''
        if self.hi is None:
            core = f'>= {num(self.lo)}'
        elif self.lo is None:
            core = f'<= {num(self.hi)}'
        else:
            core = f'{num(self.lo)} .. {num(self.hi)}'
        return core if self.off is None else f'{num(self.off)} or {core}'

    def expected(self, integer: bool = False) -> str:
        """'expected seconds in 0 .. 0.01' (the refusal of a value out of range)."""
        what = 'a whole number' if integer else _UNIT_WORDS.get(self.unit, self.unit)
        unit = f' {self.unit}' if integer and self.unit not in ('1', '-') else ''
        return f'expected {what} in {self.range_text()}{unit}'

    def hull(self) -> tuple[float | None, float | None]:
        """The closed range that holds every allowed value (``off`` included): the ROS 2
        descriptor's range."""
        lo, hi = self.lo, self.hi
        if self.off is not None:
            lo = self.off if lo is None else min(lo, self.off)
            hi = None if hi is None else max(hi, self.off)
        return lo, hi


def when(**conditions: Any) -> dict[str, tuple]:
    """One alternative of :attr:`Spec.used`: ``when(algorithm=('pi', 'smith_pi'))`` (a single
    value may be given bare: ``when(feedforward='aff', aff_path_auto=False)``)."""
    return {k: tuple(v) if isinstance(v, (tuple, list)) else (v,) for k, v in conditions.items()}


def param(default: Any, unit: str, lo: float | None = None, hi: float | None = None,
          text: str = '', *, off: float | None = None, live: bool = False,
          used: Mapping | tuple = ()) -> Any:
    """A dataclass field with its :class:`Spec` (a callable ``default`` is a default factory,
    for lists).  ``used``: one :func:`when` or a tuple of them (any one suffices)."""
    alts = (dict(used),) if isinstance(used, Mapping) else tuple(dict(u) for u in used)
    meta = {KEY: Spec(unit, text, lo, hi, off, live, alts)}
    if callable(default):
        return dataclasses.field(default_factory=default, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def spec_of(cls: type, name: str) -> Spec | None:
    """The :class:`Spec` of field ``name`` of dataclass ``cls`` (None: not declared)."""
    for f in dataclasses.fields(cls):
        if f.name == name:
            return f.metadata.get(KEY)
    return None


@functools.cache
def type_hints(cls: type) -> dict[str, Any]:
    """``typing.get_type_hints`` of a parameter dataclass, evaluated once per class (it
    evaluates every string annotation on each call: about half the time of a
    :func:`virtual_cavity.sim.config.load_scenario` before).  The mapping is shared: read it, never change it."""
    return typing.get_type_hints(cls)


def choices(cls: type, name: str) -> tuple | None:
    """The allowed values of field ``name`` (its ``Literal[...]`` annotation), else None."""
    typ = type_hints(cls).get(name)
    if typing.get_origin(typ) is typing.Literal:
        return typing.get_args(typ)
    return None


def is_used(obj: Any, name: str) -> bool:
    """Does field ``name`` of the dataclass instance ``obj`` have an effect with ``obj``'s
    choices (:attr:`Spec.used`)?"""
    s = spec_of(type(obj), name)
    if s is None or not s.used:
        return True
    return any(all(getattr(obj, k) in vals for k, vals in alt.items()) for alt in s.used)


def used_text(obj: Any, name: str) -> str:
    """Where ``name`` would be used: 'algorithm pi or smith_pi; feedforward kalman'."""
    s = spec_of(type(obj), name)
    alts = s.used if s is not None else ()
    return '; '.join(', '.join(f'{k} {" or ".join(num(v) if not isinstance(v, str) else v for v in vals)}'
                               for k, vals in alt.items()) for alt in alts)


def walk(cls: type, prefix: str = '') -> list[tuple[str, type, dataclasses.Field]]:
    """(dotted name, owning dataclass, field) of every leaf field of ``cls``, nested dataclasses
    followed (``electrical.ql``), in declaration order."""
    hints = type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        typ = hints[f.name]
        if dataclasses.is_dataclass(typ):
            out.extend(walk(typ, f'{prefix}{f.name}.'))
        else:
            out.append((f'{prefix}{f.name}', cls, f))
    return out


def live_fields(cls: type) -> tuple[str, ...]:
    """The fields of ``cls`` declared live."""
    return tuple(f.name for f in dataclasses.fields(cls)
                 if f.metadata.get(KEY) is not None and f.metadata[KEY].live)


def live_used(obj: Any) -> tuple[str, ...]:
    """The live fields of ``obj`` that its choices use: what a controller node applies during a
    run."""
    return tuple(n for n in live_fields(type(obj)) if is_used(obj, n))



def defaults(cls: type) -> dict[str, Any]:
    """{field: default} of the dataclass ``cls`` (a default factory called): a node's own
    parameters with their defaults."""
    return {f.name: f.default_factory() if f.default_factory is not dataclasses.MISSING
            else f.default for f in dataclasses.fields(cls)}


def outside(cls: type, values: Mapping[str, Any]) -> str:
    """'' when every value of ``values`` (field: value) that ``cls`` declares is within its
    range, else the first one out of it: "parameter 'reply_timeout_s' = 0.0: expected seconds
    in 0.001 .. 1e6"."""
    hints = type_hints(cls)
    for f in dataclasses.fields(cls):
        s = f.metadata.get(KEY)
        if s is None or f.name not in values or s.admits(values[f.name]):
            continue
        return f'parameter {f.name!r} = {values[f.name]!r}: {s.expected(hints[f.name] is int)}'
    return ''
