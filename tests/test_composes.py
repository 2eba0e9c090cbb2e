"""Shared Hydra composes (``torch_aitl.composes``): every config they hand out is the config Hydra's
own compose gives for the same overrides (values, interpolations, node types, flags, Hydra's
bookkeeping), errors are Hydra's own, and a run or a sweep composes once per group selection."""

from pathlib import Path

import pytest
from hydra import initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.errors import ConfigCompositionException
from hydra.types import RunMode
from omegaconf import DictConfig, ListConfig, OmegaConf

from torch_aitl.composes import share_composes, share_mode_compose
from torch_aitl.rundir import register_resolvers

ROOT = Path(__file__).resolve().parents[1]
RUN, MULTI = RunMode.RUN, RunMode.MULTIRUN
register_resolvers()


@pytest.fixture
def hydra_app():
    """Hydra as ``train.py`` sets it up (its search path, config dir), without running anything."""
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3", job_name="train"):
        yield GlobalHydra.instance().hydra


def _fresh(hydra_app, overrides, mode):
    return hydra_app.config_loader.load_configuration("config", list(overrides), mode)


def _sub(parent, key, path):
    """Rows of :func:`_nodes_of` for one child, under its path."""
    child = parent._get_node(key)
    here = f"{path}.{key}" if path else str(key)
    if isinstance(child, (DictConfig, ListConfig)):
        return [(here, *row[1:]) if row[0] == "" else (f"{here}.{row[0]}", *row[1:]) for row in _nodes_of(child)]
    return [(here, type(child).__name__, repr(child._metadata.object_type), repr(child._metadata.ref_type),
             child._get_node_flag("struct"), child._get_node_flag("readonly"))]


def _nodes_of(container):
    """Every node: its path, class, type metadata and flags (what to_yaml does not show)."""
    out = [("", type(container).__name__, repr(container._metadata.object_type), repr(container._metadata.ref_type),
            container._get_node_flag("struct"), container._get_node_flag("readonly"))]
    if container._is_missing() or container._is_none():
        return out
    keys = container.keys() if isinstance(container, DictConfig) else range(len(container))
    for key in keys:
        out += _sub(container, key, "")
    return out


def _same(a, b):
    assert OmegaConf.to_yaml(a) == OmegaConf.to_yaml(b)
    assert _nodes_of(a) == _nodes_of(b)
    assert OmegaConf.is_struct(a) and OmegaConf.is_struct(b)


CASES = [
    ([], RUN),
    (["teacher=assistive"], RUN),
    (["teacher=agnostic", "steps=10", "init_tasks=[0,1]"], RUN),
    (["steps=10", "teacher=agnostic", "seed=3"], RUN),  # a value before a group option
    (["init_tasks=[0]", "teacher=agnostic", "init_tasks=[1]", "env=car_nonlinear"], RUN),  # the last one wins
    (["teacher=curriculum", "+extra_key=1", "learner.eta=0.25", "logging.figures=false"], RUN),
    (["env=npz", "env.path=m.npz", "env.true_weights=[1.0,2.0]"], RUN),
    (["hydra.job.chdir=true", "steps=4"], RUN),  # a Hydra key other than hydra.mode: composed
    (["teacher=assistive", "hydra.mode=RUN"], RUN),
    (["teacher=assistive,agnostic"], MULTI),
    (["steps=3"], MULTI),
    (["experiment=paper"], MULTI),
    (["experiment=paper", "hydra.mode=MULTIRUN"], MULTI),
]


@pytest.mark.parametrize("overrides,mode", CASES)
def test_a_shared_compose_is_hydras_compose(hydra_app, overrides, mode):
    fresh = _fresh(hydra_app, overrides, mode)
    shared = share_composes(hydra_app.config_loader)
    assert share_composes(hydra_app.config_loader) is shared  # idempotent
    first = hydra_app.config_loader.load_configuration("config", list(overrides), mode)
    first.steps = -7  # what a caller does with its config does not reach the next one
    again = hydra_app.config_loader.load_configuration("config", list(overrides), mode)
    _same(again, fresh)
    with_mode = [*overrides, f"hydra.mode={mode.name}"]
    _same(hydra_app.config_loader.load_configuration("config", with_mode, mode), _fresh_unshared(with_mode, mode))


def _fresh_unshared(overrides, mode):
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3", job_name="train"):
        return _fresh(GlobalHydra.instance().hydra, overrides, mode)


def test_sweep_jobs_are_hydras_composes_and_each_group_selection_is_composed_once(hydra_app):
    master = hydra_app.compose_config("config", ["experiment=paper"], run_mode=MULTI)
    # The order Hydra's sweeper gives: the swept keys, then the command line's overrides.
    jobs = [[f"teacher={t}", f"init_tasks={i}", "experiment=paper", "logging.progress=false"]
            for t in ("assistive", "agnostic") for i in ("[0]", "[0,1,2,3]", "[0,1,2,3,4,5]")]
    fresh = [hydra_app.config_loader.load_sweep_config(master, job) for job in jobs]
    shared = share_composes(hydra_app.config_loader)
    for _ in range(2):  # the sweeper's check, then the launch
        for job, want in zip(jobs, fresh):
            _same(hydra_app.config_loader.load_sweep_config(master, job), want)
    assert shared.counts == {"composed": 2, "derived": 12}  # one compose per teacher


@pytest.mark.parametrize("overrides,mode", [(["stepz=10"], RUN), (["teacher=nope"], RUN), (["teacher=agnostic", "hydra.mode=NOPE"], RUN),
                                            (["teacher=assistive,agnostic"], RUN), (["hydra/launcher=a,b"], MULTI)])
def test_errors_are_hydras_own(hydra_app, overrides, mode):
    with pytest.raises(Exception) as want:
        _fresh(hydra_app, overrides, mode)
    share_composes(hydra_app.config_loader)
    with pytest.raises(type(want.value)) as got:
        hydra_app.config_loader.load_configuration("config", list(overrides), mode)
    assert str(got.value) == str(want.value)


def test_get_mode_composes_in_the_run_mode_and_the_run_takes_it(hydra_app):
    from hydra._internal.hydra import Hydra

    before = Hydra.get_mode
    try:
        share_mode_compose(multirun=False)
        share_mode_compose(multirun=False)  # idempotent: wraps Hydra's own, not itself
        assert Hydra.get_mode._aitl_original is before
        assert hydra_app.get_mode("config", ["teacher=agnostic", "steps=3"]) is None  # the config sets no mode
        cfg = hydra_app.compose_config("config", ["teacher=agnostic", "steps=3", "hydra.mode=RUN"], run_mode=RUN)
        shared = share_composes(hydra_app.config_loader)
        assert shared.counts == {"composed": 1, "derived": 2}
        _same(cfg, _fresh_unshared(["teacher=agnostic", "steps=3", "hydra.mode=RUN"], RUN))
        # A sweep override without -m: Hydra's own get_mode answers (it composes in MULTIRUN mode).
        assert hydra_app.get_mode("config", ["teacher=assistive,agnostic"]) is None
        with pytest.raises(ConfigCompositionException):
            hydra_app.compose_config("config", ["teacher=assistive,agnostic", "hydra.mode=RUN"], run_mode=RUN)
    finally:
        Hydra.get_mode = before


def test_a_hydra_without_get_mode_is_left_as_it_is(monkeypatch):
    from hydra._internal.hydra import Hydra

    monkeypatch.delattr(Hydra, "get_mode")
    share_mode_compose(multirun=False)  # nothing to share: no error, nothing installed
    assert not hasattr(Hydra, "get_mode")
