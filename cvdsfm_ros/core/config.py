"""Helpers for the typed configuration dataclasses of every component.

Each component owns one frozen dataclass with units in its field names. Fields may carry
``metadata={'help': ..., 'min': ..., 'max': ..., 'choices': (...), 'read_only': bool}``;
nodes turn those into ROS parameter descriptors and the README's parameter table is
generated from them.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from pathlib import Path
from typing import Any, Dict, Iterable, Mapping, Type, TypeVar

import yaml

C = TypeVar('C')


def cfg_field(default: Any, help: str, lo: Any = None, hi: Any = None,  # noqa: A002
              choices: Any = None, **meta: Any) -> Any:
    """Return a dataclass field carrying the project's metadata keys.

    ``lo``/``hi`` (or ``min=``/``max=``) bound the value (per element for tuples), ``choices``
    lists the allowed values, ``read_only=True`` makes the ROS parameter read-only. A list
    default becomes a tuple so that the frozen dataclass stays hashable.
    """
    info = {'help': help, **meta}
    if lo is not None:
        info['min'] = lo
    if hi is not None:
        info['max'] = hi
    if choices is not None:
        info['choices'] = tuple(choices)
    if isinstance(default, list):
        default = tuple(default)
    return dataclasses.field(default=default, metadata=info)


class ConfigError(ValueError):
    """A configuration value is missing, of the wrong type or out of range."""


def field_type(cls: type, f: dataclasses.Field) -> type:
    """Resolve a dataclass field's annotation to a runtime type."""
    hints = typing.get_type_hints(cls)
    return hints[f.name]


def validate_value(cls: type, name: str, value: Any) -> Any:
    """Check and coerce one value for field ``name`` of config class ``cls``."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    if name not in fields:
        raise ConfigError(f'{cls.__name__} has no parameter {name!r}; known: {sorted(fields)}')
    f = fields[name]
    t = field_type(cls, f)
    origin = typing.get_origin(t)
    try:
        if t is bool:
            if not isinstance(value, bool):
                raise TypeError('expected true or false')
        elif t is int:
            if isinstance(value, bool) or int(value) != value:
                raise TypeError('expected an integer')
            value = int(value)
        elif t is float:
            if isinstance(value, (bool, str)):
                raise TypeError('expected a number')
            value = float(value)  # an integer is taken as a float
            if not math.isfinite(value):
                raise ValueError('not a finite number')
        elif t is str:
            if not isinstance(value, str):
                raise TypeError('expected a string')
        elif origin in (tuple, list):
            item_t = typing.get_args(t)[0]
            value = tuple(item_t(v) for v in value)
    except (TypeError, ValueError) as e:
        raise ConfigError(f'{cls.__name__}.{name} = {value!r}: {e}') from None
    meta = f.metadata
    items = value if isinstance(value, tuple) else (value,)  # ranges apply per element
    lo, hi = meta.get('min'), meta.get('max')
    for v in items:
        if lo is not None and v < lo or hi is not None and v > hi:
            raise ConfigError(f'{cls.__name__}.{name} = {value!r} outside [{lo}, {hi}]')
    choices = meta.get('choices')
    if choices is not None and any(v not in choices for v in items):
        raise ConfigError(f'{cls.__name__}.{name} = {value!r} is not one of {list(choices)}')
    return value


def from_dict(cls: Type[C], values: Mapping[str, Any]) -> C:
    """Build a config from a mapping, validating every given value."""
    checked = {k: validate_value(cls, k, v) for k, v in values.items()}
    return cls(**checked)


def to_dict(config: Any) -> Dict[str, Any]:
    """Return a config's fields as plain YAML-able values."""
    out = {}
    for f in dataclasses.fields(config):
        v = getattr(config, f.name)
        out[f.name] = list(v) if isinstance(v, tuple) else v
    return out


def load_yaml_section(path: Path | str, node_name: str) -> Dict[str, Any]:
    """Read ``node_name: ros__parameters: {...}`` from a ROS 2 parameter YAML file."""
    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text()) or {}
    except (OSError, yaml.YAMLError) as e:
        raise ConfigError(f'cannot read parameter file {path}: {e}') from None
    section = doc.get(node_name) or doc.get('/' + node_name) or doc.get('/**') or {}
    return dict(section.get('ros__parameters', {}))


def parse_overrides(items: Iterable[str], sections: Mapping[str, type]) -> Dict[str, Dict]:
    """Parse ``SECTION.FIELD=VALUE`` strings into validated values per section.

    ``sections`` maps a section name to its config class; a value is read as YAML (``0.1``,
    ``true``, ``[1, 2]``, a string) and checked like a parameter file's. With a single section
    the ``SECTION.`` prefix may be left out. Raises ConfigError naming the bad item.
    """
    out: Dict[str, Dict] = {name: {} for name in sections}
    for item in items:
        key, eq, text = item.partition('=')
        if not eq or not key:
            raise ConfigError(f'{item!r}: expected SECTION.FIELD=VALUE')
        section, dot, name = key.rpartition('.')
        if not dot and len(sections) == 1:
            section = next(iter(sections))
        if section not in sections:
            raise ConfigError(f'{item!r}: unknown section {section!r}; known: {sorted(sections)}')
        try:
            value = yaml.safe_load(text) if text else ''
        except yaml.YAMLError as e:
            raise ConfigError(f'{item!r}: {e}') from None
        cls = sections[section]
        out[section][name] = validate_value(cls, name, value)
    return out
