"""Settings: what every part of a search shares as configuration, and `--set`.

A part (a descriptor space, a selection rule, an archive policy, ...) is a frozen dataclass whose
fields are its settings, declared with `setting(default, doc)`, and a search's configuration is
a frozen dataclass of parts. This module owns what is common to all of them: the `Part` base
class with its registry of kinds (`Selection.KINDS["nsga2"]`), the validation helpers whose
errors name the field, the value and the rule (`fail`, `check_int`, ...), applying overrides
(`PART=kind`, `PART.FIELD=value`, `FIELD=value`, from the command line's text or from Python
values) before anything is traced, and the description `qdjax show` prints.
"""
from __future__ import annotations

import dataclasses
import difflib
import math
import numbers
import typing
from collections.abc import Iterable, Mapping
from typing import Any, ClassVar

import jax
import numpy as np


def per_backend(cpu: Any, accelerator: Any) -> Any:
    """The value of an automatic setting for the backend JAX runs on: on a CPU the serial or
    memory-saving choice, on an accelerator the batched one that fills it."""
    return cpu if jax.default_backend() == "cpu" else accelerator


def setting(default: Any, doc: str) -> Any:
    """A settings field with its one-line documentation (shown by `qdjax show`)."""
    return dataclasses.field(default=default, metadata={"doc": doc})


def fail(field: str, value: Any, allowed: str) -> typing.NoReturn:
    raise ValueError(f"{field}={value!r} is invalid: {allowed}")


#: Settings end up in int32 / float32 arrays: beyond these they would wrap or become inf.
INT32_MAX = 2**31 - 1
FLOAT32_MAX = float(np.finfo(np.float32).max)


def check_int(name: str, value: Any, minimum: int, maximum: int | None = None) -> None:
    """An integer in [minimum, maximum] (at most INT32_MAX)."""
    maximum = INT32_MAX if maximum is None else min(maximum, INT32_MAX)
    if isinstance(value, bool) or not isinstance(value, int) or not minimum <= value <= maximum:
        fail(name, value, f"must be an integer >= {minimum}" + (f" and <= {maximum}" if maximum != INT32_MAX else
                                                                 f" (at most {INT32_MAX}: int32)"))


def check_number(name: str, value: Any, low: float, high: float = math.inf, *, low_open: bool = False,
                 high_open: bool = False) -> None:
    """A finite real number in [low, high] (open at either end if asked)."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    in_range = ok and abs(value) <= FLOAT32_MAX  # a float32 setting: larger would be inf on the device
    ok = ok and (value > low if low_open else value >= low) and (value < high if high_open else value <= high)
    if not ok:
        lo = f"{'>' if low_open else '>='} {low}"
        hi = "" if high == math.inf else f" and {'<' if high_open else '<='} {high}"
        fail(name, value, f"must be a finite number {lo}{hi}")
    if not in_range:
        fail(name, value, f"must be a float32 number (|x| <= {FLOAT32_MAX:.4g})")


def check_choice(name: str, value: Any, choices: Iterable[str]) -> None:
    choices = tuple(choices)
    if value not in choices:
        fail(name, value, f"must be one of {', '.join(choices)}")


class Part:
    """Base of every part. A family (descriptor spaces, selections, ...) declares its own
    `KINDS` registry; every subclass with a `kind` name registers itself there, so that
    `--set selection=nsga2` can find it. `validate(name)` checks the settings' own ranges
    (cross-part rules are the search's)."""

    KINDS: ClassVar[dict[str, type]] = {}
    kind: ClassVar[str] = ""
    summary: ClassVar[str] = ""

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        if "KINDS" in cls.__dict__:
            return
        if cls.__dict__.get("kind"):
            cls.KINDS[cls.kind] = cls

    def validate(self, name: str) -> None:
        """Raise ValueError naming `name.field` for a setting out of range."""

    def check(self, search) -> None:
        """Raise ValueError when the rest of the composition lacks what this part needs."""


def part_slots(config_cls: type) -> dict[str, type]:
    """{field: part family} for the fields of a configuration that hold parts."""
    hints = typing.get_type_hints(config_cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(config_cls)
            if isinstance(hints[f.name], type) and issubclass(hints[f.name], Part)}


def _plain(value: Any) -> Any:
    """numpy scalars as Python numbers (np.float32(0.1) is a float setting like 0.1)."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, numbers.Integral) and not isinstance(value, bool):
        return int(value)
    return value


def convert(text: str, annotation: Any, name: str) -> Any:
    """A setting's value from the command line's text, by the field's type."""
    text = text.strip()
    if annotation is bool:
        lowered = text.lower()
        if lowered in ("1", "true", "yes", "on"):
            return True
        if lowered in ("0", "false", "no", "off"):
            return False
        fail(name, text, "must be true or false")
    if annotation is int:
        try:
            return int(text)
        except ValueError:
            fail(name, text, "must be an integer")
    if annotation is float:
        try:
            return float(text)
        except ValueError:
            fail(name, text, "must be a number")
    if typing.get_origin(annotation) is tuple:
        parts = [p.strip() for p in text.replace("(", "").replace(")", "").split(",") if p.strip()]
        element = next((a for a in typing.get_args(annotation) if a is not Ellipsis and a is not type(None)), str)
        if element is float:
            try:
                return tuple(float(p) for p in parts)
            except ValueError:
                fail(name, text, "must be comma-separated numbers")
        return tuple(parts)
    return text


def _suggest(key: str, valid: list[str]) -> str:
    tail = key.split(".")[-1]
    close = [v for v in valid if v.split(".")[-1] == tail] or difflib.get_close_matches(key, valid, n=3)
    return f"; did you mean {' or '.join(close)}?" if close else ""


def _field_names(obj) -> list[str]:
    return [f.name for f in dataclasses.fields(obj) if f.init]


def valid_keys(config) -> list[str]:
    """Every key `apply_settings` accepts for this configuration."""
    slots = part_slots(type(config))
    keys = []
    for f in dataclasses.fields(config):
        keys.append(f.name)
        if f.name in slots:
            keys += [f"{f.name}.{n}" for n in _field_names(getattr(config, f.name))]
    return keys


def apply_settings(config, settings: Mapping[str, Any], from_text: bool = False, prefix: str = ""):
    """A new configuration with `settings` applied: {'selection': 'nsga2' or a Selection,
    'selection.objectives': ..., 'unroll': 4}. Values are text to convert (`from_text`, the
    command line) or Python values. Parts are swapped before fields are set, whatever the order,
    and the result is not validated yet (the search validates it as a whole)."""
    slots = part_slots(type(config))
    top = {f.name: f for f in dataclasses.fields(config)}
    swaps, fields = {}, {}
    for key, value in settings.items():
        name, _, field = key.partition(".")
        if name not in top:
            raise ValueError(f"unknown setting {prefix + key!r}{_suggest(key, valid_keys(config))}; "
                             f"valid: {', '.join(prefix + k for k in valid_keys(config))}")
        (fields if field or name not in slots else swaps)[key] = _plain(value)
    for key, value in swaps.items():
        family = slots[key]
        if isinstance(value, Part):
            if not isinstance(value, family):
                fail(prefix + key, value, f"must be a {family.__name__}")
            part = value
        else:
            check_choice(prefix + key, value, family.KINDS)
            part = family.KINDS[value]()
        config = dataclasses.replace(config, **{key: part})
    for key, value in fields.items():
        name, _, field = key.partition(".")
        if not field:  # a top-level setting that is not a part
            if from_text:
                value = convert(str(value), typing.get_type_hints(type(config))[name], prefix + key)
            config = dataclasses.replace(config, **{name: value})
            continue
        part = getattr(config, name)
        names = _field_names(part)
        if field not in names:
            have = f"its settings: {', '.join(names)}" if names else "it has no settings"
            raise ValueError(f"unknown setting {prefix + key!r}: {prefix + name} is {part.kind!r} and {have} "
                             f"(to use another kind: --set {prefix + name}=KIND, one of {', '.join(type(part).KINDS)})")
        if from_text:
            value = convert(str(value), typing.get_type_hints(type(part))[field], prefix + key)
        config = dataclasses.replace(config, **{name: dataclasses.replace(part, **{field: value})})
    return config


def flatten_overrides(overrides: Mapping[str, Any], config) -> dict[str, Any]:
    """Python keyword overrides as dotted settings: {'generation': {'population': 20}} ->
    {'generation.population': 20}; a part value or a kind name swaps the part, and so does a
    'kind' key in a dict ({'scheduler': {'kind': 'ucb', 'c': 2.0}}, the form `to_dict` writes)."""
    slots = part_slots(type(config))
    out = {}
    for name, value in overrides.items():
        if name in slots and isinstance(value, Mapping):
            value = dict(value)
            if "kind" in value:
                out[name] = value.pop("kind")
            out.update({f"{name}.{k}": v for k, v in value.items()})
        else:
            out[name] = value
    return out


def describe(config, prefix: str = "") -> list[str]:
    """The lines `qdjax show` prints: every part with its kind and every setting with its
    value and documentation."""
    slots = part_slots(type(config))
    lines = []
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if f.name in slots:
            lines.append(f"{prefix}{f.name} = {value.kind}: {type(value).summary}")
            for g in dataclasses.fields(value):
                v = getattr(value, g.name)
                shown = ",".join(map(str, v)) if isinstance(v, tuple) else v
                lines.append(f"{prefix}  {f.name}.{g.name} = {shown}   {g.metadata.get('doc', '')}")
        else:
            lines.append(f"{prefix}{f.name} = {value}   {f.metadata.get('doc', '')}")
    return lines


def to_dict(config) -> dict[str, Any]:
    """A configuration as JSON-ready data: every part as {"kind": ..., setting: value}."""
    slots = part_slots(type(config))
    out: dict[str, Any] = {}
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if f.name in slots:
            out[f.name] = {"kind": value.kind, **{g.name: getattr(value, g.name) for g in dataclasses.fields(value)}}
        else:
            out[f.name] = value
    return out


def typed_fields(cls: type, items: Mapping[str, str], prefix: str = "") -> dict[str, Any]:
    """{'field': typed value} from {'field': text} for the fields of a dataclass (an environment)."""
    fields = {f.name for f in dataclasses.fields(cls) if f.init}
    hints = typing.get_type_hints(cls)
    out = {}
    for key, text in items.items():
        if key not in fields:
            valid = ", ".join(prefix + k for k in sorted(fields))
            raise ValueError(f"unknown setting {prefix + key!r}; valid: {valid}")
        out[key] = convert(text, hints.get(key, str), prefix + key)
    return out


def parse_items(items: Iterable[str]) -> dict[str, str]:
    """{'key': 'text'} from ['key=text', ...] (the command line's --set)."""
    out = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"--set {item!r}: expected KEY=VALUE")
        key, text = item.split("=", 1)
        out[key.strip()] = text.strip()
    return out
