"""The batched experiment: batched == one-at-a-time, reproducibility, assistive beats agnostic."""

import pytest
import torch

from torch_aitl.experiment import build_experiment

BASE = {"seed": 3, "learner": {"eta": 0.5, "init": {"method": "gradient", "iters": 30}}, "init_tasks": [0, 1, 2, 3]}


def _cfg(name, steps, runs, **kw):
    cfg = {**BASE, "steps": steps, "runs": runs, "teacher": {"name": name, **kw.get("teacher", {})}}
    if "learner" in kw:
        cfg["learner"] = {**BASE["learner"], **kw["learner"]}
    return cfg


@pytest.mark.parametrize("teacher", ["assistive", "agnostic"])
def test_batched_runs_equal_one_at_a_time_runs(teacher):
    cfg = _cfg(teacher, steps=6, runs=4)
    batched = build_experiment(cfg).run().stacked()
    for r in (0, 3):
        single = build_experiment(cfg, run_ids=[r]).run().stacked()
        assert torch.equal(single["task"][:, 0], batched["task"][:, r])
        for k in ("lambda_dist", "mu_dist_T4", "value_gap"):
            torch.testing.assert_close(single[k][:, 0], batched[k][:, r], atol=1e-10, rtol=0)


def test_same_seed_same_numbers_other_seed_other_numbers():
    a = build_experiment(_cfg("agnostic", 5, 3)).run().stacked()
    b = build_experiment(_cfg("agnostic", 5, 3)).run().stacked()
    assert torch.equal(a["lambda_dist"], b["lambda_dist"])
    c = build_experiment({**_cfg("agnostic", 5, 3), "seed": 4}).run().stacked()
    assert not torch.equal(a["lambda_dist"], c["lambda_dist"])


def test_history_shapes_and_columns():
    exp = build_experiment(_cfg("assistive", 4, 2))
    h = exp.run().stacked()
    for k in ("lambda_dist", "mu_dist_T4", "mu_dist_T7", "mu_gap_grass", "mu_gap_HOV", "value_gap", "task"):
        assert h[k].shape == (5, 2), k
    assert (h["task"][0] == -1).all() and (h["task"][1:] >= 0).all()
    assert {"delta", "beta", "eta"} <= set(exp.columns)


def test_projection_keeps_every_iterate_in_omega():
    exp = build_experiment(_cfg("agnostic", 8, 3, learner={"eta": 50.0, "radius": 4.0, "schedule": "constant"}))
    norms = []
    exp.run(lambda t, row: norms.append(exp.learner.params.norm(dim=-1)))
    assert torch.stack(norms).max() <= 4.0 + 1e-9
    assert torch.stack(norms)[1:].max() > 3.99  # the big steps really hit the boundary


def test_assistive_beats_agnostic_on_a_short_run():
    steps, runs = 30, 8
    ass = build_experiment(_cfg("assistive", steps, runs, teacher={"include_expected": True})).run().stacked()
    agn = build_experiment(_cfg("agnostic", steps, runs, learner={"schedule": "inv_sqrt"})).run().stacked()
    d0 = ass["lambda_dist"][0].mean()
    assert torch.allclose(agn["lambda_dist"][0].mean(), d0)
    a, b = ass["lambda_dist"][-1].mean(), agn["lambda_dist"][-1].mean()
    assert a < 0.5 * b, (a, b)
    assert a < 0.5 * d0


def test_summary_reports_algorithm_outputs():
    exp = build_experiment(_cfg("agnostic", 4, 2))
    exp.run()
    s = exp.summary()
    assert s["output"].startswith("lambda_avg")
    torch.testing.assert_close(exp.learner.averaged_params(), exp.learner.lam_sum / 4)


@pytest.mark.parametrize(
    "patch, match",
    [({"steps": 0}, "steps"), ({"runs": 0}, "runs"), ({"init_tasks": [0, 9]}, "init_tasks"),
     ({"learner": {"eta": -1.0}}, "learner.eta"), ({"dtype": "float16"}, "dtype")],
)
def test_bad_values_are_rejected_with_the_key(patch, match):
    with pytest.raises(ValueError, match=match):
        build_experiment({**_cfg("agnostic", 3, 2), **patch})
