"""What every Hydra command line shares: Hydra's own errors in one line, and each option's meaning in ``--help``.

:func:`hydra_command` runs a ``hydra.main`` function with Hydra's documented ``HYDRA_FULL_ERROR=1``
(so that Hydra raises its errors instead of printing them) and turns the errors of the command
line itself (an unknown group option, an unknown key, a key of another world, an override that
does not parse) into one ``error:`` line and exit status 2, as the config checks do. With
``HYDRA_FULL_ERROR=1`` set by the user, Hydra's full traces are left alone.

:func:`help_template` is the OmegaConf resolver ``${aitl_help:<command>}`` that makes each
command's ``hydra.help.template`` (Hydra's documented way to write an application's ``--help``):
after the header and the groups it lists every key of the config that ``--help`` composed (with
the command line's group options, so ``teacher=curriculum --help`` lists the curriculum
teacher's keys), its value and its description, from the schemas' fields.
"""

from __future__ import annotations

import os
import sys
from dataclasses import fields, is_dataclass
from pathlib import Path
from typing import Any, Callable

from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf

from .rundir import remove_unused_sweep_dir

__all__ = ["hydra_command", "command_line_error", "options_help", "help_template", "register_help", "SweepStarted"]

_ENV = "HYDRA_FULL_ERROR"
_SWEEP_DIRS: list[Path] = []  # the sweep directories this process's -m sweeps started (SweepStarted)


class SweepStarted(Callback):
    """Hydra callback (``hydra.callbacks`` in ``conf/*.yaml``): notes a ``-m`` sweep's directory, so
    that a sweep refused for a bad job option leaves none behind (Hydra's sweeper writes
    ``multirun.yaml`` there before it composes the jobs)."""

    def on_multirun_start(self, config, **kwargs) -> None:
        _SWEEP_DIRS.append(Path(str(config.hydra.sweep.dir)))


def command_line_error(err: Exception) -> str | None:
    """The one-line message for Hydra's error ``err`` about the command line, or ``None`` if it is
    another error (one the command did not make).

    >>> from hydra.errors import MissingConfigException
    >>> command_line_error(MissingConfigException("", "teacher/x", ["agnostic", "assistive"]))
    'teacher=x is invalid; expected an option of teacher: one of [agnostic, assistive]'
    """
    from hydra.errors import ConfigCompositionException, MissingConfigException, OverrideParseException

    if isinstance(err, MissingConfigException):
        missing = err.missing_cfg_file or ""
        group, _, option = missing.rpartition("/")
        if group and err.options is not None:
            return f"{group}={option} is invalid; expected an option of {group}: one of [{', '.join(err.options)}]"
        return f"{missing or 'the config'} is missing ({_first_line(err)}); expected a config of the package"
    if isinstance(err, OverrideParseException):
        return (f"{err.override} is not an override ({_first_line(err)}); expected key=value, group=option or "
                "a sweep a,b,c (https://hydra.cc/docs/advanced/override_grammar/basic/)")
    if isinstance(err, ConfigCompositionException):
        cause = err.__cause__
        key = getattr(cause, "full_key", None)
        parent = getattr(cause, "parent_node", None)
        if key and isinstance(parent, DictConfig) and str(err).startswith("Could not override"):
            value = _override_value(str(key))
            keys = [k for k in parent.keys() if k != "hydra"]
            where = str(key).rpartition(".")[0]
            owner = f"{where}={parent.get('name')}" if where and isinstance(parent.get("name"), str) else where
            scope = f"a key of {owner}" if owner else "a key of the config"
            return f"{key}={value} is invalid; expected {scope}: one of [{', '.join(map(str, keys))}]"
        return _first_line(err)
    return None


def hydra_command(app: Callable[[], Any]) -> Any:
    """``app()`` (a ``hydra.main`` function) with Hydra's errors about the command line reported in
    one ``error:`` line and exit status 2 (:func:`command_line_error`), and so is a file or
    directory that cannot be used (an ``OSError`` naming it); other errors propagate."""
    if os.environ.get(_ENV):
        return app()  # the user asked for Hydra's full traces
    os.environ[_ENV] = "1"
    try:
        return app()
    except Exception as err:  # noqa: BLE001 - only Hydra's errors about the command line are reworded
        message = command_line_error(err)
        if message is None and isinstance(err, OSError) and err.filename:
            # e.g. Hydra making the output directory on a read-only file system
            message = f"cannot use {err.filename}: {err.strerror or err}; choose another directory (hydra.run.dir=...)"
        if message is None:
            raise
        while _SWEEP_DIRS:
            remove_unused_sweep_dir(_SWEEP_DIRS.pop())
        print(f"error: {message}", file=sys.stderr)
        sys.exit(2)
    finally:
        os.environ.pop(_ENV, None)


def _first_line(err: Exception) -> str:
    return str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__


def _override_value(key: str) -> str:
    """The value the command line gave ``key`` (``?`` if it gave none, e.g. a key set by a preset)."""
    for arg in sys.argv[1:]:
        name, eq, value = arg.lstrip("+~").partition("=")
        if eq and name == key:
            return value
    return "?"


# ------------------------------------------------------------------------------------- --help


def _schemas() -> dict[str, type]:
    from ..config import Config, ScotConfig
    from .demos import DemosConfig
    from .fit import FitAppConfig

    return {"train": Config, "fit": FitAppConfig, "scot": ScotConfig, "demos": DemosConfig}


def _docs(schema: Any, prefix: str, out: dict[str, str]) -> None:
    """``out[dotted key] =`` the description of every field of the dataclass instance ``schema``."""
    for f in fields(schema):
        key = f"{prefix}{f.name}"
        if "doc" in f.metadata:
            out[key] = f.metadata["doc"]
        if is_dataclass(getattr(schema, f.name)):
            _docs(getattr(schema, f.name), key + ".", out)


def _descriptions(command: str, cfg: dict) -> dict[str, str]:
    """``dotted key -> description`` for ``command``'s config ``cfg`` with its chosen group options."""
    from ..config import GROUPS, Config

    out: dict[str, str] = {}
    _docs(Config(), "", out)  # keys a world implies in every command (init_tasks, learner.radius)
    _docs(_schemas()[command](), "", out)
    for group, options in GROUPS.items():
        node = cfg.get(group)
        name = node.get("name") if isinstance(node, dict) else None
        if name in options:
            _docs(options[name](), f"{group}.", out)
    return out


def _leaves(node: Any, prefix: str):
    if isinstance(node, dict) and node and not (prefix and "_target_" in node):
        for k, v in node.items():
            yield from _leaves(v, f"{prefix}{k}.")
    else:
        yield prefix[:-1], node


def _shown(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return str(value).lower()
    return str(value)


def options_help(command: str, *, _root_: DictConfig) -> str:
    """The ``Options`` section of ``command``'s ``--help``: ``key=value  description`` per line."""
    cfg = OmegaConf.to_container(_root_, resolve=False)
    cfg.pop("hydra", None)
    docs = _descriptions(command, cfg)
    rows = [(f"{key}={_shown(value)}", docs.get(key, "")) for key, value in _leaves(cfg, "")]
    width = min(max(len(k) for k, _ in rows), 36)
    lines = [f"  {k:<{width}}  {d}".rstrip() if len(k) <= width else f"  {k}\n  {'':<{width}}  {d}".rstrip()
             for k, d in rows]
    return "\n".join(lines).replace("$", "$$")  # Hydra fills the template in with string.Template


def help_template(command: str, *, _root_: DictConfig) -> str:
    """``hydra.help.template`` of ``command``: ``hydra.help.header``, the config groups, the
    options (:func:`options_help`) and ``hydra.help.footer``."""
    h = _root_.hydra.help
    return (f"{h.header}\n\n== Groups (group=option) ==\n$APP_CONFIG_GROUPS\n"
            f"== Options (key=value: the value in this config, and what it means) ==\n"
            f"{options_help(command, _root_=_root_)}\n\n{h.footer}\n")


def register_help() -> None:
    """Register ``${aitl_help:<command>}`` (:func:`help_template`) with OmegaConf (idempotent)."""
    OmegaConf.register_new_resolver("aitl_help", help_template, replace=True)
