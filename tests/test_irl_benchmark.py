"""The IRL benchmark (torch_aitl.irl_benchmark, python -m torch_aitl.app.benchmark_irl): per-run features
against one FunctionalReward per world, the protocol's invariants, and the command at a tiny size."""

import os

import pytest
import torch

from torch_aitl.app.benchmark_irl import main
from torch_aitl.envs.objectworld import make_objectworld
from torch_aitl.irl_benchmark import LayoutReward, demos_to_reach, run_benchmark
from torch_aitl.rewards import FunctionalReward, MLPReward


def test_layout_reward_is_each_worlds_functional_reward():
    worlds = [make_objectworld(5, num_objects=4, layout_seed=s) for s in range(3)]
    torch.manual_seed(0)
    module = MLPReward(4, hidden=[8]).double()
    fns = [FunctionalReward(module, w.mdp) for w in worlds]
    lay = LayoutReward(fns[0], torch.stack([w.mdp.features for w in worlds]))
    theta = fns[0].theta0 + 0.1 * torch.randn(3, fns[0].num_params)
    r = lay(theta)
    for k in range(3):
        assert torch.allclose(r[k], fns[k](theta[k]), atol=1e-12)
    u = torch.randn(3, 25)
    th = theta.clone().requires_grad_()
    (lay(th) * u).sum().backward()
    assert torch.allclose(lay.vjp(theta, u), th.grad, atol=1e-12)


def test_a_tiny_benchmark_is_deterministic_and_nonnegative():
    kw = dict(size=5, seeds=range(2), demos=(2, 6), models=("linear", "mlp", "conv"), horizon=8, iters=3,
              world_options={"num_objects": 7})
    a, b = run_benchmark("objectworld", **kw), run_benchmark("objectworld", **kw)
    assert bool((a.true_rewards > 0).any()) and bool((a.true_rewards < 0).any())
    for m in ("linear", "mlp", "conv"):
        assert a.train[m].shape == (2, 2) == a.transfer[m].shape
        assert torch.equal(a.train[m], b.train[m]) and torch.equal(a.transfer[m], b.transfer[m])
        assert bool((a.train[m] > -1e-9).all()) and bool((a.transfer[m] > -1e-9).all())
        assert a.rewards[m].shape == (2, 2, 25)
    assert float(a.train["linear"].max()) > 0.01  # three Adam steps do not make an optimal reward


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="world"):
        run_benchmark("carworld")
    with pytest.raises(ValueError, match="demos"):
        run_benchmark("binaryworld", size=4, demos=(8, 4))
    with pytest.raises(ValueError, match="models"):
        run_benchmark("binaryworld", size=4, models=("gp",))


def test_the_command_writes_table_and_figures(tmp_path):
    out = str(tmp_path / "bench")
    res = main(["--size", "8", "--seeds", "2", "--demos", "2", "4", "--iters", "2", "--horizon", "6", "--out", out])
    assert [r.world for r in res] == ["objectworld", "binaryworld"]
    table = open(os.path.join(out, "table.md")).read()
    assert "### binaryworld" in table and "conv train" in table and "| 4 |" in table
    assert os.path.getsize(os.path.join(out, "evd.png")) > 0 and os.path.getsize(os.path.join(out, "rewards.png")) > 0


def test_demos_to_reach_is_the_first_mark_below_the_level():
    evd = torch.tensor([[3.0, 3.0, 3.0], [1.5, 2.5, 0.9], [0.8, 2.2, 1.2]])
    assert demos_to_reach(evd, torch.tensor([0, 5, 10]), 1.0).tolist() == [10, -1, 5]


def test_the_teaching_command_at_a_tiny_size(tmp_path):
    out = str(tmp_path / "teach")
    (res,) = main(["--teaching", "--teach-size", "4", "--teach-objects", "3", "--teach-steps", "4", "--teach-runs", "2",
                   "--levels", "1.0", "--out", out])
    assert res.steps.tolist() == [0, 1, 2, 3, 4] and set(res.evd) == {"assistive", "agnostic", "curriculum"}
    assert all(v.shape == (5, 2) and bool((v > -1e-9).all()) for v in res.evd.values())
    assert torch.equal(res.evd["agnostic"][0], res.evd["curriculum"][0])  # the same initial reward
    assert bool((res.evd["agnostic"][0] > 0.1).all())  # a world with rewards of both signs: EVD starts positive
    text = open(os.path.join(out, "teaching.md")).read()
    assert "| curriculum |" in text and "demos to EVD <= 1" in text


def test_fit_evd_reads_the_reward_on_each_world():
    from torch_aitl.envs.binaryworld import make_binaryworld
    from torch_aitl.evd import expected_value_difference
    from torch_aitl.irl_benchmark import fit_evd

    w = make_binaryworld(5, layout_seed=3)
    params = torch.linspace(-1, 1, 9)
    out = fit_evd(w, params, transfer_worlds=2)
    assert out["train"] == pytest.approx(float(expected_value_difference(w.mdp, w.true_reward(), w.mdp.features @ params)))
    t1 = w.redraw(1000 + 3 * 2 + 1)
    assert out["transfer"][1] == pytest.approx(float(expected_value_difference(t1.mdp, t1.true_reward(), t1.mdp.features @ params)))
    fn = FunctionalReward(MLPReward(9).double(), w.mdp)
    out = fit_evd(w, fn.theta0, model="mlp", seed=0)
    assert out["train"] == pytest.approx(float(expected_value_difference(w.mdp, w.true_reward(), fn(fn.theta0))))
    with pytest.raises(ValueError, match="transfer_worlds"):
        fit_evd(object(), params, transfer_worlds=1)


def test_fit_command_reports_evd_on_transfer_worlds(tmp_path):
    import json
    import subprocess
    import sys

    from torch_aitl.demonstrations import sample_trajectories, save_demonstrations
    from torch_aitl.evd import optimal_policy

    w = make_objectworld(6, num_objects=7)
    demos = sample_trajectories(w.mdp, optimal_policy(w.mdp, w.true_reward()), torch.arange(36), horizon=10,
                                generator=torch.Generator().manual_seed(0))
    save_demonstrations(tmp_path / "D.npz", demos)
    out = tmp_path / "out"
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    res = subprocess.run([sys.executable, "-m", "torch_aitl.app.fit", "env=objectworld", "env.size=6", "env.num_objects=7",
                          f"demos={tmp_path / 'D.npz'}", "fit.l2=0.1", "eval.transfer_worlds=2", "logging.progress=false",
                          "logging.tensorboard=false", "logging.figures=false", f"hydra.run.dir={out}"],
                         cwd=tmp_path, capture_output=True, text=True, timeout=600, env={"PYTHONPATH": root, "PATH": "/usr/bin:/bin"})
    assert res.returncode == 0, res.stderr
    evd = json.loads((out / "summary.json").read_text())["evd"]
    assert len(evd["transfer"]) == 2 and evd["train"] >= -1e-9
    assert "on 2 transfer worlds" in res.stdout.splitlines()[-2]
