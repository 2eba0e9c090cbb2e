"""Config checks that run before any computation: one clear message naming the key and what is allowed."""

from __future__ import annotations

from typing import Any, Mapping

from omegaconf import OmegaConf

from .learners import SCHEDULES
from .targets import EXPERTS
from .teachers import TEACHERS

NUM_LANES_DEFAULT = 8


class ConfigError(ValueError):
    """A config value is out of range or of the wrong type."""


def _need(cond: bool, key: str, value: Any, allowed: str) -> None:
    if not cond:
        raise ConfigError(f"{key}={value!r} is invalid; expected {allowed}")


def _number(cfg, key: str, *, lo=None, hi=None, lo_open=False, hi_open=False, integer=False, allowed=None) -> None:
    v = OmegaConf.select(cfg, key)
    kind = "an integer" if integer else "a number"
    ok_type = isinstance(v, int) if integer else isinstance(v, (int, float))
    ok_type = ok_type and not isinstance(v, bool)
    desc = allowed or kind
    _need(ok_type, key, v, desc)
    if lo is not None:
        _need(v > lo if lo_open else v >= lo, key, v, desc)
    if hi is not None:
        _need(v < hi if hi_open else v <= hi, key, v, desc)


def _bool(cfg, key: str) -> None:
    v = OmegaConf.select(cfg, key)
    _need(isinstance(v, bool), key, v, "true or false")


def validate(cfg: Mapping) -> None:
    """Raise :class:`ConfigError` for the first invalid value of a ``train.py`` config."""
    if OmegaConf.select(cfg, "resume"):
        return  # the run's own saved config is used, and was validated when it started
    _number(cfg, "steps", lo=1, integer=True, allowed="an integer >= 1 (demonstrations per run)")
    _number(cfg, "runs", lo=1, integer=True, allowed="an integer >= 1")
    _number(cfg, "seed", lo=0, integer=True, allowed="an integer >= 0")
    _number(cfg, "threads", lo=1, integer=True, allowed="an integer >= 1 (torch intra-op threads)")
    _need(OmegaConf.select(cfg, "dtype") in ("float64", "float32"), "dtype", OmegaConf.select(cfg, "dtype"),
          "one of ['float32', 'float64']")
    device = str(OmegaConf.select(cfg, "device"))
    if device.startswith("cuda"):
        import torch

        _need(torch.cuda.is_available(), "device", device, "'cpu' (no CUDA device is available here)")
    else:
        _need(device == "cpu", "device", device, "'cpu' or 'cuda[:N]'")
    _number(cfg, "env.gamma", lo=0, hi=1, hi_open=True, allowed="a discount in [0, 1)")
    _number(cfg, "env.slip", lo=0, hi=1, allowed="a probability in [0, 1]")
    _number(cfg, "env.rows", lo=1, integer=True, allowed="an integer >= 1")
    _number(cfg, "env.layout_seed", lo=0, integer=True, allowed="an integer >= 0")
    _bool(cfg, "env.normalize_weights")
    _number(cfg, "expert.fit_lr", lo=0, lo_open=True, allowed="a positive step size")
    _number(cfg, "expert.fit_iters", lo=1, integer=True, allowed="an integer >= 1")
    for key in ("logging.tensorboard", "logging.figures", "logging.progress"):
        _bool(cfg, key)
    _number(cfg, "logging.flush_every", lo=1, integer=True, allowed="an integer >= 1 (steps between flushes)")
    _number(cfg, "learner.eta", lo=0, lo_open=True, allowed="a positive learning rate")
    _number(cfg, "learner.radius", lo=0, lo_open=True, allowed="a positive radius r of Omega")
    sched = OmegaConf.select(cfg, "learner.schedule")
    _need(sched in SCHEDULES, "learner.schedule", sched, f"one of {list(SCHEDULES)}")
    im = OmegaConf.select(cfg, "learner.init.method")
    _need(im in ("lbfgs", "gradient"), "learner.init.method", im, "one of ['lbfgs', 'gradient']")
    _number(cfg, "learner.init.iters", lo=0, integer=True, allowed="an integer >= 0")
    _number(cfg, "learner.init.lr", lo=0, lo_open=True, allowed="a positive step size")
    _number(cfg, "learner.init.demos_per_task", lo=0, integer=True, allowed="an integer >= 0 (0: exact)")
    kind = OmegaConf.select(cfg, "expert.kind")
    _need(kind in EXPERTS, "expert.kind", kind, f"one of {list(EXPERTS)}")
    _number(cfg, "expert.scale", lo=0, lo_open=True, allowed="a positive number")
    name = OmegaConf.select(cfg, "teacher.name")
    _need(name in TEACHERS, "teacher.name", name, f"one of {list(TEACHERS)}")
    if name == "assistive":
        _number(cfg, "teacher.demos_per_start", lo=0, integer=True, allowed="an integer >= 1 (pool size per start state)")
        inc = OmegaConf.select(cfg, "teacher.include_expected")
        _need(isinstance(inc, bool), "teacher.include_expected", inc, "true or false")
        n = OmegaConf.select(cfg, "teacher.demos_per_start")
        _need(n > 0 or inc, "teacher.demos_per_start", n, "an integer >= 1 (or 0 with teacher.include_expected=true)")
    _validate_world_and_reward(cfg, name)
    lanes = OmegaConf.select(cfg, "env.lanes")
    num_lanes = len(lanes) if lanes is not None else NUM_LANES_DEFAULT
    tasks = OmegaConf.select(cfg, "init_tasks")
    _need(OmegaConf.is_list(tasks) or isinstance(tasks, (list, tuple)), "init_tasks", tasks,
          f"a list of task indices in 0..{num_lanes - 1}")
    for k in tasks:
        _need(isinstance(k, int) and 0 <= k < num_lanes, "init_tasks", list(tasks),
              f"task indices in 0..{num_lanes - 1} (unknown task {k!r})")
    for k in OmegaConf.select(cfg, "metrics.mu_tasks") or []:
        _need(isinstance(k, int) and 0 <= k < num_lanes, "metrics.mu_tasks", k, f"task indices in 0..{num_lanes - 1}")


def _validate_world_and_reward(cfg, teacher: str) -> None:
    """``env.name`` (and a nonlinear world's interactions) and the ``reward`` group (README, Neural reward features)."""
    from .envs.car_world import FEATURE_NAMES
    from .experiment import WORLDS
    from .neural import FIT_OPTIMIZERS, NEURAL_TEACHERS, OPTIMIZERS

    world = OmegaConf.select(cfg, "env.name")
    _need(world in WORLDS, "env.name", world, f"one of {list(WORLDS)}")
    if world == "car_nonlinear":
        for j, inter in enumerate(OmegaConf.select(cfg, "env.interactions") or []):
            feats = OmegaConf.select(inter, "features") if OmegaConf.is_config(inter) else None
            ok = feats is not None and len(feats) >= 2 and all(f in FEATURE_NAMES for f in feats)
            _need(ok, f"env.interactions[{j}].features", feats, f">= 2 feature names from {list(FEATURE_NAMES)}")
            _number(inter, "weight", allowed=f"a number (env.interactions[{j}].weight)")
    reward = OmegaConf.select(cfg, "reward.name")
    if reward is None or reward == "linear":
        return
    target = OmegaConf.select(cfg, "reward.model._target_")
    _need(isinstance(target, str) and bool(target), "reward.model._target_", target,
          "a dotted path to an nn.Module mapping features (S, d) to rewards (S,)")
    kind = OmegaConf.select(cfg, "expert.kind")
    _need(kind == "soft", "expert.kind", kind, f"'soft' with reward={reward} (a hard expert has no finite MCE-IRL optimum)")
    _need(teacher in NEURAL_TEACHERS, "teacher.name", teacher,
          f"one of {list(NEURAL_TEACHERS)} with reward={reward} (the synthetic teacher needs a linear reward)")
    opt = OmegaConf.select(cfg, "reward.optimizer")
    _need(opt in OPTIMIZERS, "reward.optimizer", opt, f"one of {list(OPTIMIZERS)}")
    _number(cfg, "reward.eta", lo=0, lo_open=True, allowed="a positive learning rate")
    if OmegaConf.select(cfg, "reward.radius") is not None:
        _number(cfg, "reward.radius", lo=0, lo_open=True, allowed="a positive radius, or null for no projection")
    fit = OmegaConf.select(cfg, "reward.fit.optimizer")
    _need(fit in FIT_OPTIMIZERS, "reward.fit.optimizer", fit, f"one of {list(FIT_OPTIMIZERS)}")
    _number(cfg, "reward.fit.lr", lo=0, lo_open=True, allowed="a positive step size")
    _number(cfg, "reward.fit.iters", lo=0, integer=True, allowed="an integer >= 0")
