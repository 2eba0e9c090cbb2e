"""The structured configs: one source of defaults, the same config from Hydra and from a dict,
and every value that can break a run refused before any computation, naming its key."""

import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from torch_aitl.config import ENVS, REWARDS, TEACHERS, Config, ConfigError, load_config, validate

ROOT = Path(__file__).resolve().parents[1]


def _compose(overrides=()):
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return compose("config", overrides=list(overrides))


def test_hydra_defaults_are_the_dataclass_defaults():
    assert load_config(_compose()) == Config()
    assert load_config({}) == Config()


# env=npz and env=gym have mandatory keys (a file, an id): tests/test_cli_worlds.py compares them.
@pytest.mark.parametrize("group, names", [("teacher", TEACHERS), ("env", ("car", "car_nonlinear")),
                                          ("reward", ("linear", "mlp"))])
def test_every_option_is_the_same_from_hydra_and_from_a_dict(group, names):
    for name in names:
        from_hydra = load_config(_compose([f"{group}={name}"]))
        from_dict = load_config({group: {"name": name}})
        assert from_hydra == from_dict, name


def test_a_dict_config_gets_what_the_hydra_option_implies():
    assert load_config({"teacher": {"name": "assistive"}}).teacher.include_expected is True
    assert load_config({"teacher": {"name": "agnostic"}}).learner.schedule == "inv_sqrt"
    assert load_config({"teacher": {"name": "agnostic"}, "learner": {"schedule": "constant"}}).learner.schedule == "constant"
    # A given reward module replaces the default whole: it does not inherit the MLP's arguments.
    own = load_config({"reward": {"name": "custom", "model": {"_target_": "x.Y", "width": 3}}}).reward.model
    assert own == {"_target_": "x.Y", "width": 3}


def test_no_group_yaml_restates_a_default():
    # Group options live in the ConfigStore only; conf/ holds the defaults list and the presets
    # (and the __init__.py that makes it the package torch_aitl.conf).
    assert sorted(p.name for p in (ROOT / "conf").iterdir() if p.name != "__pycache__") == [
        "__init__.py", "config.yaml", "experiment", "fit.yaml", "scot.yaml"]
    assert set(REWARDS) == {"linear", "mlp", "custom", "quadratic"}


BAD = [
    ("learner.eta=inf", "learner.eta"), ("learner.eta=1e300", "learner.eta"), ("learner.eta=nan", "learner.eta"),
    ("expert.scale=inf", "expert.scale"), ("expert.scale=1e20", "expert.scale"),
    ("learner.radius=inf", "learner.radius"), ("learner.radius=1e15", "learner.radius"),
    ("env.weights=[0,0,0,0,0,0,0,0,0,0]", "env.weights"), ("env.weights=[nan,1,0,0,0,0,0,0,0,0]", r"env.weights\[0\]"),
    ("env.weights=[1,2]", "env.weights"), ("env.lanes_per_task=abc", "env.lanes_per_task"),
    ("env.lanes_per_task=0", "env.lanes_per_task"), ("env.gamma=1", "env.gamma"), ("steps=abc", "steps"),
    ("+learner.etta=1", "learner.etta"), ("teacher=synthetic;teacher.beta=-1", "teacher.beta"),
    ("metrics.mu_tasks=[9]", "metrics.mu_tasks"), ("metrics.feature_gaps={wings: 1}", "metrics.feature_gaps"),
    ("dtype=float32;expert.scale=1e7", "expert.scale"), ("reward=mlp;reward.eta=inf", "reward.eta"),
    ("reward=mlp;reward.radius=-1", "reward.radius"), ("env=car_nonlinear;env.interactions=[{features: [HOV, car1], weight: .inf}]",
                                                       r"env.interactions\[0\].weight"),
]


@pytest.mark.parametrize("override, key", BAD)
def test_values_that_break_a_run_are_refused_naming_key_and_value(override, key):
    with pytest.raises(ConfigError, match=rf"^{key}=.* is invalid; expected ") as err:
        validate(_compose(override.split(";")))
    assert "\n" not in str(err.value)


def test_scales_the_dtype_can_hold_pass():
    # The limits are about precision, not taste: the paper's scales and much larger ones are fine.
    for override in ("expert.scale=1e6", "learner.radius=1e9", "learner.eta=1e100", "dtype=float32;expert.scale=100"):
        validate(_compose(override.split(";")))


def test_a_bad_value_exits_2_with_one_line_before_any_computation(tmp_path):
    res = subprocess.run([sys.executable, str(ROOT / "train.py"), f"hydra.run.dir={tmp_path}", "learner.eta=inf"],
                         cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert res.returncode == 2
    assert res.stderr.strip() == "error: learner.eta=inf is invalid; expected a positive finite learning rate, or auto"
    assert not (tmp_path / "metrics.csv").exists()


def test_an_unknown_option_exits_nonzero_listing_the_options(tmp_path):
    res = subprocess.run([sys.executable, str(ROOT / "train.py"), f"hydra.run.dir={tmp_path}", "env=moon"],
                         cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert res.returncode != 0
    assert all(name in res.stderr for name in ENVS)
