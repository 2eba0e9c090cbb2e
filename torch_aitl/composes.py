"""Fewer Hydra composes: each distinct selection of config-group options is composed once per process.

A compose (defaults list, files, merges) takes about 0.2 s on a 2-core machine, and
``python train.py`` paid for several where one would do:

* Hydra composes the whole config to read ``hydra.mode`` (``Hydra.get_mode``), then composes it
  again to run, with ``hydra.mode=RUN`` (or ``MULTIRUN``) appended to the overrides;
* a sweep composes every job twice (the sweeper checks the batch, then the launcher runs it), and
  jobs that differ only in values, not in group options (``init_tasks=[0]`` against
  ``init_tasks=[0,1,2,3]``), each from scratch.

:func:`share_composes` gives a config loader a ``load_configuration`` that splits the overrides
into those that choose what is merged (group options, Hydra's own keys, sweeps) and those that
only set values (Hydra's own rule: a key that is not a config group, or a dict value; of Hydra's
keys only ``hydra.mode``). The first are composed once and kept; each call takes a copy and
applies the value overrides as the compose would have: Hydra's ``_apply_overrides_to_config``
after the merge, in command-line order, ``hydra.overrides`` listed in command-line order,
``hydra.job.override_dirname`` recomputed. A value override never changes the defaults list
(Hydra's defaults interpolate group choices only), so the result is the config a fresh compose
gives (``tests/test_composes.py`` compares the two,
key by key and value by value, for runs, sweeps and the paper sweep). Anything outside this
(a config that sets ``hydra.searchpath``, an override the fast path cannot parse or apply) is
composed by Hydra as before, and raises Hydra's own error.

:func:`share_mode_compose` makes ``Hydra.get_mode`` compose through it in the mode the command
will run in (``train.py`` knows whether it was given ``-m``), so the run's compose is the copy.
"""

from __future__ import annotations

import copy
from typing import Any, Sequence

from omegaconf import DictConfig, OmegaConf

__all__ = ["share_composes", "share_mode_compose"]

#: Hydra's own keys a value override may set: ``hydra.mode`` (which ``hydra.main`` appends) changes its own
#: value and the overrides list only. Any other ``hydra.*`` override is composed afresh.
_HYDRA_VALUE_KEYS = ("hydra.mode",)


def _parse(overrides: Sequence[str]) -> list:
    from hydra.core.override_parser.overrides_parser import OverridesParser

    return OverridesParser.create().parse_overrides(overrides=list(overrides))


def _sets_a_value_only(repository, override) -> bool:
    if override.is_sweep_override():
        return False
    if override.is_hydra_override():
        return override.get_key_element() in _HYDRA_VALUE_KEYS
    # Hydra's rule for what is not a defaults-list override (hydra._internal.defaults_list.Overrides).
    return isinstance(override.value(), dict) or not repository.group_exists(override.key_or_group)


class _SharedComposes:
    """The ``load_configuration`` that :func:`share_composes` installs (see the module docstring)."""

    def __init__(self, loader) -> None:
        self.loader = loader
        self.compose = loader.load_configuration  # Hydra's own, bound to this loader
        self.kept: dict[tuple, DictConfig] = {}
        self.counts = {"composed": 0, "derived": 0}

    def __call__(self, config_name: str | None, overrides: list[str], run_mode: Any, from_shell: bool = True,
                 validate_sweep_overrides: bool = True) -> DictConfig:
        try:
            parsed = _parse(overrides)
            value_only = [_sets_a_value_only(self.loader.repository, o) for o in parsed]
            if validate_sweep_overrides:  # as the compose validates, over every override
                self.loader.validate_sweep_overrides_legal(overrides=parsed, run_mode=run_mode, from_shell=from_shell)
        except Exception:  # noqa: BLE001 - let Hydra compose it and raise its own error
            return self._composed(config_name, overrides, run_mode, from_shell, validate_sweep_overrides)
        values = [o for o, v in zip(parsed, value_only) if v]
        groups = [o.input_line for o, v in zip(parsed, value_only) if not v]
        key = (config_name, str(run_mode), tuple(groups))
        base = self.kept.get(key)
        if base is None:
            base = self._composed(config_name, groups, run_mode, from_shell, validate_sweep_overrides)
            if OmegaConf.select(base, "hydra.searchpath"):
                return self._composed(config_name, overrides, run_mode, from_shell, validate_sweep_overrides)
            self.kept[key] = base
        cfg = copy.deepcopy(base)  # the kept one stays as composed
        if not values:
            return cfg
        try:
            return self._apply(cfg, parsed, values)
        except Exception:  # noqa: BLE001 - e.g. a key that does not exist: Hydra's error, from a full compose
            return self._composed(config_name, overrides, run_mode, from_shell, validate_sweep_overrides)

    def _composed(self, *args) -> DictConfig:
        self.counts["composed"] += 1
        return self.compose(*args)

    def _apply(self, cfg: DictConfig, parsed: list, values: list) -> DictConfig:
        """What the compose does with the value overrides after the merge (``_load_configuration_impl``'s order).

        The compose applies every config override after merging the defaults, in command-line
        order; group options only choose what is merged, so the value overrides (which touch
        other keys than the Hydra overrides the base applied) may follow the base's compose.
        The overrides lists are rebuilt in command-line order.
        """
        from hydra._internal.config_loader_impl import ConfigLoaderImpl, get_overrides_dirname

        ConfigLoaderImpl._apply_overrides_to_config(values, cfg)
        lists = cfg.hydra.overrides
        lists.hydra.clear()
        lists.task.clear()
        for override in parsed:
            (lists.hydra if override.is_hydra_override() else lists.task).append(override.input_line)
        dirname = cfg.hydra.job.config.override_dirname
        cfg.hydra.job.override_dirname = get_overrides_dirname(
            overrides=[o for o in parsed if not o.is_hydra_override()], kv_sep=dirname.kv_sep,
            item_sep=dirname.item_sep, exclude_keys=dirname.exclude_keys)
        self.counts["derived"] += 1
        return cfg


def share_composes(config_loader) -> _SharedComposes:
    """Give ``config_loader`` (Hydra's ``ConfigLoaderImpl``) the shared ``load_configuration``; idempotent.

    Every caller of the loader goes through it: ``Hydra.compose_config`` (the run's and the
    sweep's master config) and ``load_sweep_config`` (each sweep job, for the sweeper's check
    and for the launch). Returns the installed object (``.counts``: composes made and configs
    derived from a kept compose).
    """
    shared = config_loader.__dict__.get("load_configuration")
    if isinstance(shared, _SharedComposes):
        return shared
    shared = _SharedComposes(config_loader)
    config_loader.load_configuration = shared
    return shared


def share_mode_compose(multirun: bool) -> None:
    """Let ``Hydra.get_mode`` compose through :func:`share_composes`, in ``RUN`` mode (``MULTIRUN`` if ``multirun``).

    Hydra's own ``get_mode`` composes in ``MULTIRUN`` mode without checking sweep overrides,
    and discards the config; composed in the mode the command runs in, it is the run's compose
    (the run then appends ``hydra.mode=RUN``, a value override). Where that compose fails (a sweep
    override without ``-m``, a missing group option) or the guess of the mode was wrong (a
    config that sets ``hydra.mode``), Hydra's ``get_mode`` answers as before. For this process.
    """
    try:
        from hydra._internal.hydra import Hydra
        from hydra.types import RunMode
    except ImportError:  # not the Hydra this was written against: it composes as it always did
        return
    if not callable(getattr(Hydra, "get_mode", None)):
        return
    original = getattr(Hydra.get_mode, "_aitl_original", Hydra.get_mode)

    def get_mode(self, config_name, overrides):
        shared = share_composes(self.config_loader)
        try:
            cfg = shared(config_name, list(overrides), RunMode.MULTIRUN if multirun else RunMode.RUN)
        except Exception:  # noqa: BLE001
            return original(self, config_name, overrides)
        return cfg.hydra.mode

    get_mode._aitl_original = original
    Hydra.get_mode = get_mode
