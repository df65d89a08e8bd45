"""Override fields of nested config dataclasses from a plain mapping (a YAML or JSON file).

`apply_overrides(cfg, {"randomization": {"lighting": {"p_shadow": 0.0}}})` returns a copy of
`cfg` with that one field changed. Unknown names and values of the wrong kind raise `InputError`
naming the setting, so a typo in a settings file is caught before any work starts.
"""

from __future__ import annotations

import dataclasses
import json
import os

import yaml

from ctrnetx.errors import InputError


def _coerce(current, value, where: str, any_length: bool = False):
    """`value` checked against the kind of `current`; a tuple field typed `tuple[X, ...]`
    (`any_length`) takes a list of any length, coerced like the field's first element (numbers
    when the field is empty)."""
    if isinstance(current, bool):
        if not isinstance(value, bool):
            raise InputError(f"setting {where} must be true or false, got {value!r}")
        return value
    if isinstance(current, (int, float)) and not isinstance(current, bool):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise InputError(f"setting {where} must be a number, got {value!r}")
        if isinstance(current, int) and not float(value).is_integer():
            raise InputError(f"setting {where} must be a whole number, got {value!r}")
        return type(current)(value)
    if isinstance(current, tuple) and any_length:
        if not isinstance(value, (list, tuple)):
            raise InputError(f"setting {where} must be a list, got {value!r}")
        like = current[0] if current else 0.0
        return tuple(_coerce(like, v, f"{where}[{i}]") for i, v in enumerate(value))
    if isinstance(current, tuple):
        if not isinstance(value, (list, tuple)) or len(value) != len(current):
            raise InputError(f"setting {where} must be a list of {len(current)} values, got {value!r}")
        return tuple(_coerce(c, v, f"{where}[{i}]") for i, (c, v) in enumerate(zip(current, value)))
    if current is None or isinstance(current, str):
        if value is not None and not isinstance(value, str):
            raise InputError(f"setting {where} must be text, got {value!r}")
        return value
    return value


def apply_overrides(cfg, overrides: dict, where: str = "", locked: tuple[str, ...] = ()):
    """A copy of dataclass `cfg` with `overrides` applied (nested dicts for nested dataclasses).
    Top-level names in `locked` are refused (they have their own command-line options)."""
    if not isinstance(overrides, dict):
        raise InputError(f"settings{' for ' + where if where else ''} must be a mapping of names to values")
    types = {f.name: str(f.type) for f in dataclasses.fields(cfg)}
    fields = set(types)
    changes = {}
    for key, value in overrides.items():
        name = f"{where}.{key}" if where else str(key)
        if key in locked:
            raise InputError(f"setting {name} has its own command-line option; remove it from the settings file")
        if key not in fields:
            raise InputError(f"unknown setting {name}; known here: {', '.join(sorted(fields))}")
        current = getattr(cfg, key)
        if current is None and value is not None and ("float" in types[key] or "int" in types[key]):
            current = 0.0 if "float" in types[key] else 0  # an optional number left unset: coerce as that number
        if dataclasses.is_dataclass(current):
            changes[key] = apply_overrides(current, value, name)
        else:
            changes[key] = _coerce(current, value, name, any_length=", ...]" in types[key])
    return dataclasses.replace(cfg, **changes)


def read_settings_file(path: str) -> dict:
    """A YAML or JSON mapping from `path`."""
    if not os.path.exists(path):
        raise InputError(f"settings file not found: {path}")
    try:
        with open(path) as f:
            data = json.load(f) if path.endswith(".json") else yaml.safe_load(f)
    except (json.JSONDecodeError, yaml.YAMLError, UnicodeDecodeError) as e:
        raise InputError(f"cannot parse settings file {path}: {str(e).splitlines()[0]}") from None
    if not isinstance(data, dict):
        raise InputError(f"settings file {path} must hold a mapping of names to values")
    return data
