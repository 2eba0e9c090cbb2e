"""Teaching edge cases: duplicate candidates, a learner already at lambda*, the boundary of Omega, float32."""

import torch

from torch_aitl.experiment import build_experiment
from torch_aitl.learners import project_ball

CFG = {"steps": 3, "runs": 2, "seed": 0, "learner": {"eta": 0.5, "init": {"method": "gradient", "iters": 10}},
       "teacher": {"name": "assistive", "demos_per_start": 3, "include_expected": True}}


def test_pool_of_duplicate_candidates_picks_deterministically_and_finitely():
    exp = build_experiment(CFG)
    pool = exp.teacher.mu_pool
    exp.teacher.mu_pool = pool[:, :, :1].expand_as(pool).clone()  # every candidate of a start repeated
    a = exp.teacher.choose(exp.learner, 1)
    b = exp.teacher.choose(exp.learner, 1)
    assert torch.equal(a.starts, b.starts) and torch.equal(a.mu_xi, b.mu_xi)
    for v in a.extras.values():
        assert torch.isfinite(v).all()


def test_learner_at_lambda_star_stays_finite_and_near():
    exp = build_experiment(CFG)
    exp.learner.lam = exp.target.lam_star.expand(2, -1).clone()
    exp.learner.load_state_dict(exp.learner.state_dict())  # recompute its policy statistics
    row = exp.step()
    for k, v in row.items():
        assert torch.isfinite(v.double()).all(), k
    assert (row["beta"] == 0).all()  # no direction to move in: the synthetic optimum is the learner itself
    assert row["lambda_dist"].max() < 0.5


def test_learner_on_the_boundary_of_omega():
    cfg = {**CFG, "learner": {**CFG["learner"], "radius": 4.0, "eta": 20.0}}
    exp = build_experiment(cfg)
    direction = torch.ones(2, 10, dtype=exp.learner.lam.dtype)
    exp.learner.lam = project_ball(100 * direction, 4.0)
    exp.learner.load_state_dict(exp.learner.state_dict())
    for _ in range(3):
        row = exp.step()
        assert (exp.learner.params.norm(dim=-1) <= 4.0 + 1e-9).all()
        for k, v in row.items():
            assert torch.isfinite(v.double()).all(), k


def test_float32_experiment_runs_finite_and_close_to_float64():
    h64 = build_experiment({**CFG, "teacher": {"name": "agnostic"}}).run().stacked()
    h32 = build_experiment({**CFG, "dtype": "float32", "teacher": {"name": "agnostic"}}).run().stacked()
    assert h32["lambda_dist"].dtype == torch.float32
    assert torch.isfinite(h32["lambda_dist"]).all()
    torch.testing.assert_close(h32["lambda_dist"].double(), h64["lambda_dist"], atol=1e-3, rtol=1e-3)
    assert torch.equal(h32["task"], h64["task"])
