"""Configuration helpers: typed `key=value` overrides and validation errors that name the field.

Every algorithm's configuration is a frozen dataclass validated in plain Python before anything
is traced, so a bad value fails fast with the field, the value and what is allowed.
"""
from __future__ import annotations

import dataclasses
import typing
from typing import Any, Iterable

import jax


def per_backend(cpu: Any, accelerator: Any) -> Any:
    """The value of an automatic setting for the backend JAX runs on: on a CPU the serial or
    memory-saving choice, on an accelerator the batched one that fills it."""
    return cpu if jax.default_backend() == "cpu" else accelerator


def fail(field: str, value: Any, allowed: str) -> typing.NoReturn:
    raise ValueError(f"{field}={value!r} is invalid: {allowed}")


def check_int(name: str, value: Any, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        fail(name, value, f"must be an integer >= {minimum}")


def check_choice(name: str, value: Any, choices: Iterable[str]) -> None:
    choices = tuple(choices)
    if value not in choices:
        fail(name, value, f"must be one of {', '.join(choices)}")


def _convert(text: str, annotation: Any, name: str) -> Any:
    origin = typing.get_origin(annotation)
    if annotation is bool or annotation == "bool":
        lowered = text.strip().lower()
        if lowered in ("1", "true", "yes", "on"):
            return True
        if lowered in ("0", "false", "no", "off"):
            return False
        fail(name, text, "must be true or false")
    if annotation in (int, "int"):
        try:
            return int(text)
        except ValueError:
            fail(name, text, "must be an integer")
    if annotation in (float, "float"):
        try:
            return float(text)
        except ValueError:
            fail(name, text, "must be a number")
    if origin is tuple or str(annotation).startswith("tuple"):
        parts = [p for p in text.replace("(", "").replace(")", "").split(",") if p.strip()]
        try:
            return tuple(float(p) for p in parts)
        except ValueError:
            fail(name, text, "must be comma-separated numbers")
    return text


def parse_overrides(config_cls: type, items: Iterable[str], prefix: str = "") -> dict[str, Any]:
    """{'field': typed value} from ['field=value', ...], checked against the dataclass fields."""
    fields = {f.name: f for f in dataclasses.fields(config_cls) if f.init}
    hints = typing.get_type_hints(config_cls)
    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"--set {item!r}: expected key=value")
        key, text = item.split("=", 1)
        key = key.strip()
        if key not in fields:
            valid = ", ".join(prefix + k for k in sorted(fields))
            raise ValueError(f"unknown --set key {prefix + key!r}; valid keys: {valid}")
        out[key] = _convert(text.strip(), hints.get(key, str), prefix + key)
    return out
