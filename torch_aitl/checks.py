"""Checks of config values: the leaf that every config schema (library or application) builds on.

A check takes ``(key, raw value)`` and returns the value to use, or raises :class:`ConfigError`
with a one-line message that names the key, the value and what was expected. :func:`opt`
declares a dataclass field with its default, its check and its description. This module
imports nothing of the package.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import field
from typing import Any, Callable

__all__ = ["ConfigError", "fail", "integer", "number", "boolean", "one_of", "optional", "auto_or", "anything", "string",
           "integer_list", "number_list", "task_map", "opt", "mapping_of"]


class ConfigError(ValueError):
    """A config value is out of range or of the wrong type."""


def fail(key: str, value: Any, expected: str) -> None:
    """Raise the :class:`ConfigError` ``<key>=<value> is invalid; expected <expected>``."""
    raise ConfigError(f"{key}={value!r} is invalid; expected {expected}")


def integer(lo: int | None = None, hi: int | None = None, what: str = "") -> Callable[[str, Any], int]:
    expected = ("an integer" + (f" >= {lo}" if lo is not None else "") + (f" <= {hi}" if hi is not None else "")
                + (f" ({what})" if what else ""))

    def check(key, v):
        if isinstance(v, bool) or not isinstance(v, int) or (lo is not None and v < lo) or (hi is not None and v > hi):
            fail(key, v, expected)
        return int(v)

    return check


def number(lo: float | None = None, hi: float | None = None, *, lo_open: bool = False, hi_open: bool = False,
           what: str = "a finite number") -> Callable[[str, Any], float]:
    def check(key, v):
        ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
        ok = ok and (lo is None or (v > lo if lo_open else v >= lo)) and (hi is None or (v < hi if hi_open else v <= hi))
        if not ok:
            fail(key, v, what)
        return float(v)

    return check


def boolean(key, v):
    if not isinstance(v, bool):
        fail(key, v, "true or false")
    return v


def one_of(options) -> Callable[[str, Any], Any]:
    def check(key, v):
        if v not in options:
            fail(key, v, f"one of {list(options)}")
        return v

    return check


def optional(inner: Callable[[str, Any], Any]) -> Callable[[str, Any], Any]:
    return lambda key, v: None if v is None else inner(key, v)


def auto_or(inner: Callable[[str, Any], Any]) -> Callable[[str, Any], Any]:
    """``"auto"`` (a default resolved once the world is built) or what ``inner`` accepts."""
    return lambda key, v: "auto" if v == "auto" else inner(key, v)


def anything(key, v):
    return v


def string(key, v):
    if not isinstance(v, str) or not v:
        fail(key, v, "a non-empty string")
    return v


def integer_list(key, v):
    if not isinstance(v, (list, tuple)) or any(isinstance(k, bool) or not isinstance(k, int) for k in v):
        fail(key, v, "a list of integers")
    return [int(k) for k in v]


def number_list(key, v):
    if not isinstance(v, (list, tuple)):
        fail(key, v, "a list of numbers")
    for j, x in enumerate(v):
        if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
            fail(f"{key}[{j}]", x, "a finite number")
    return [float(x) for x in v]


def task_map(key, v):
    if not isinstance(v, Mapping) or any(isinstance(k, bool) or not isinstance(k, int) for k in v.values()):
        fail(key, v, "a mapping feature name -> task index, e.g. {grass: 4, HOV: 7}")
    return {str(f): int(k) for f, k in v.items()}


def opt(default: Any, check: Callable[[str, Any], Any], doc: str = "") -> Any:
    """A config field: its default, its check and what it means (``doc``, shown in docs/architecture.md)."""
    meta = {"check": check, "doc": doc}
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda d=default: type(d)(d), metadata=meta)
    return field(default=default, metadata=meta)


def mapping_of(cfg: Any) -> dict:
    """``cfg`` (a Hydra/OmegaConf config or any mapping) as a plain, mutable dict of plain values;
    refused unless a mapping."""
    raw = plain(cfg)
    if not isinstance(raw, Mapping):
        fail("config", raw, "a mapping")
    return dict(raw)


def plain(cfg: Any) -> Any:
    """``cfg`` with OmegaConf containers (resolved) and nested mappings as plain dicts and lists.

    OmegaConf is used only when it is already imported (a config from Hydra); the library never
    imports it for a plain mapping."""
    import sys

    omegaconf = sys.modules.get("omegaconf")
    if omegaconf is not None and isinstance(cfg, (omegaconf.DictConfig, omegaconf.ListConfig)):
        return omegaconf.OmegaConf.to_container(cfg, resolve=True)
    if isinstance(cfg, Mapping):
        return {k: plain(v) for k, v in cfg.items()}
    if isinstance(cfg, (list, tuple)):
        return [plain(v) for v in cfg]
    return cfg

