"""The configs of the command lines in Hydra's ConfigStore.

Every schema is a dataclass of the library (:mod:`torch_aitl.config`, :mod:`torch_aitl.app.fit`):
its field defaults are THE defaults. :func:`register` stores them in Hydra's ConfigStore, so
that the packaged ``conf/*.yaml`` files only *select* options. The entry points call it before
Hydra composes; a world's schema added with :func:`torch_aitl.config.register_env` before that
is an ``env=`` option like the built-in ones.
"""

from __future__ import annotations

from dataclasses import asdict

from hydra.core.config_store import ConfigStore

from ..config import GROUPS, IMPLIED, TEACHER_PRESETS, Config, ScotConfig, group_defaults

__all__ = ["register", "compose"]


def _store(cs: ConfigStore, group: str, name: str) -> None:
    implied = IMPLIED.get((group, name))
    if implied is None:
        cs.store(group=group, name=name, node=group_defaults(group, name))
    else:  # a global option: the group's node and what it implies
        cs.store(group=group, name=name, node={group: group_defaults(group, name), **implied}, package="_global_")


def register() -> None:
    """Store every schema's defaults in Hydra's ConfigStore (``base_config``, ``scot_config`` and each group option)."""
    cs = ConfigStore.instance()
    top = asdict(Config())
    for g in GROUPS:
        top.pop(g)
    cs.store(name="base_config", node=top)
    scot = asdict(ScotConfig())
    scot.pop("env")
    cs.store(name="scot_config", node={"defaults": [{"env": "car"}, "_self_"], **scot})
    for group, options in GROUPS.items():
        for name in options:
            _store(cs, group, name)
    for preset, (name, values) in TEACHER_PRESETS.items():
        cs.store(group="teacher", name=preset, node={**group_defaults("teacher", name), **values})


def compose(overrides=(), *, config_name: str = "config"):
    """The config a command line with ``overrides`` gets (``config_name``: ``config`` for
    ``aitl-train``, ``fit`` for ``aitl-fit``), composed by Hydra's compose API from the packaged
    configs, for scripts and notebooks."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_module

    register()
    with initialize_config_module(config_module="torch_aitl.conf", version_base="1.3"):
        return hydra_compose(config_name=config_name, overrides=list(overrides))
