"""SCOT (torch_aitl/scot.py) against slow references: loops, Farkas' lemma, brute-force set cover, a toy by hand."""

import itertools
import math

import numpy as np
import pytest
import torch
from scipy.optimize import nnls

from torch_aitl.envs.car_world import make_car_world
from torch_aitl.mdp import TabularMDP
from torch_aitl.scot import (
    behavioural_equivalence_class,
    candidate_demonstrations,
    coverage,
    deduplicate,
    greedy_disagreement,
    greedy_set_cover,
    hard_expert,
    q_feature_expectations,
    remove_redundant,
    scot,
    scot_experiment,
    value_gap,
    implied_halfspaces,
)

GAMMA = 0.9


# --------------------------------------------------------------------------- worlds
def toy_mdp():
    """Three start states, each a one-step choice, then the terminal state. Features are 2-d.

    ::

        A (0) --a0--> G (1, 0)   --a1--> M (0, 1)   --a2--> H (.5, .5)
        B (1) --a0--> G (1, 0)   --a1--> E (0, 0)   --a2--> E
        C (2) --a0--> G (1, 0)   --a1--> Y (-1, 1)  --a2--> Y
        G, M, H, E, Y: every action -> terminal (8). Starts have phi = 0.

    With ``w = (1, 0.5)`` the expert takes ``a0`` everywhere; the half-spaces are
    ``gamma (phi(G) - phi(next))``: at A ``(1, -1)`` and ``(.5, -.5)`` (one direction), at B
    ``(1, 0)`` twice, at C ``(2, -1)`` twice. So 6 raw, 3 unique, and ``(2, -1) = (1, -1) + (1, 0)``
    is implied by the other two: 2 irredundant. The demonstrations from A and B cover them; the
    one from C covers nothing irredundant, so SCOT's set is {A, B}.
    """
    S, A = 9, 3
    nxt = {0: (3, 4, 5), 1: (3, 6, 6), 2: (3, 7, 7)}
    T = np.zeros((S, A, S))
    for s in range(S):
        for a in range(A):
            T[s, a, nxt[s][a] if s in nxt else 8] = 1.0
    phi = np.zeros((S, 2))
    phi[3], phi[4], phi[5], phi[7] = (1, 0), (0, 1), (0.5, 0.5), (-1, 1)
    init = np.zeros(S)
    init[:3] = 1 / 3
    term = np.zeros(S, dtype=bool)
    term[8] = True
    return TabularMDP(T, phi, GAMMA, init, term, dtype=torch.float64), torch.tensor([1.0, 0.5])


def random_mdp(seed, S=7, A=3, d=3):
    """A dense stochastic MDP whose last state is terminal (every action reaches it with some chance)."""
    rng = np.random.default_rng(seed)
    T = rng.dirichlet(np.ones(S) * 0.5, size=(S, A))
    T[:, :, -1] += 0.1
    T /= T.sum(-1, keepdims=True)
    T[-1] = 0
    T[-1, :, -1] = 1
    phi = rng.normal(size=(S, d))
    init = np.full(S, 1 / (S - 1))
    init[-1] = 0
    term = np.zeros(S, dtype=bool)
    term[-1] = True
    return TabularMDP(T, phi, GAMMA, init, term, dtype=torch.float64), torch.as_tensor(rng.normal(size=d))


# ----------------------------------------------------------------------- references
def ref_halfspaces(mdp, w, tie_tol=1e-9):
    """The slow way: numpy value iteration, tie sets, mu^pi by a dense solve, loops over (s, a, s') and (s, a, b)."""
    T = mdp.dense_transitions().numpy()
    S, A, _ = T.shape
    term = mdp.terminal.numpy()
    phi = mdp.features.numpy() * ~term[:, None]
    r = phi @ w.numpy()
    V = np.zeros(S)
    for _ in range(3000):  # numpy value iteration to convergence (gamma = 0.9: 3000 sweeps is plenty)
        Q = r[:, None] + mdp.gamma * T @ V
        V = np.where(term, 0.0, Q.max(1))
    Q = r[:, None] + mdp.gamma * T @ V
    opt = np.zeros((S, A), dtype=bool)
    for s in range(S):
        scale = max(1.0, np.abs(Q[s]).max())
        for a in range(A):
            opt[s, a] = Q[s, a] >= Q[s].max() - tie_tol * scale
    pi = opt / opt.sum(1, keepdims=True)
    P = np.zeros((S, S))
    for s in range(S):
        if not term[s]:
            for a in range(A):
                P[s] += pi[s, a] * T[s, a]
    mu = np.linalg.solve(np.eye(S) - mdp.gamma * P, phi)
    mu_sa = np.zeros((S, A, phi.shape[1]))
    for s in range(S):
        for a in range(A):
            if not term[s]:
                mu_sa[s, a] = phi[s] + mdp.gamma * sum(T[s, a, t] * mu[t] for t in range(S))
    rows = []
    for s in range(S):
        if term[s]:
            continue
        for a in range(A):
            for b in range(A):
                if opt[s, a] and not opt[s, b]:
                    rows.append((s, a, b, mu_sa[s, a] - mu_sa[s, b]))
    return opt, mu_sa, rows


def in_cone(v, gens):
    """Farkas: ``w . v >= 0`` is implied by ``w . g >= 0 (g in gens)`` iff ``v`` is a non-negative
    combination of the ``g`` (the system is homogeneous, so always feasible). NNLS residual."""
    if len(gens) == 0:
        return np.linalg.norm(v) < 1e-9
    _, res = nnls(np.asarray(gens).T, np.asarray(v), maxiter=5000)
    return res < 1e-7


def ref_greedy(cover):
    cover = [set(np.nonzero(row)[0]) for row in cover]
    covered, picks = set(), []
    while True:
        gains = [len(c - covered) for c in cover]
        if not gains or max(gains) == 0:
            return picks, covered
        best = gains.index(max(gains))
        picks.append(best)
        covered |= cover[best]


# ---------------------------------------------------------------------------- toy
def test_toy_by_hand():
    mdp, w = toy_mdp()
    bec = behavioural_equivalence_class(mdp, w)
    assert bec.expert.optimal[:3].tolist() == [[True, False, False]] * 3
    assert bec.expert.optimal[3:].all()  # one-step states: every action goes to the terminal state
    assert bec.raw.vectors.shape[0] == 6 and bec.unique.shape[0] == 3 and int(bec.essential.sum()) == 2
    r2 = math.sqrt(2)
    expect = torch.tensor([[1 / r2, -1 / r2], [1.0, 0.0]])
    assert torch.allclose(bec.constraints, expect, atol=1e-12)
    res = scot(mdp, w)
    assert len(res.pool) == 3 and res.uncovered == 0
    assert sorted(res.demos.start_states.tolist()) == [0, 1]
    assert res.picks.numel() == 2


def test_toy_without_the_redundant_test_would_need_all_three():
    mdp, w = toy_mdp()
    bec = behavioural_equivalence_class(mdp, w)
    res = scot(mdp, w)
    # Covering every unique half-space (not only the irredundant ones) needs the demo from C too.
    picks, covered = greedy_set_cover(implied_halfspaces(mdp, bec, res.pool))
    assert covered.all() and picks.numel() == 3


# ------------------------------------------------------------------ half-spaces
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_halfspaces_match_loop_reference(seed):
    mdp, w = random_mdp(seed)
    opt, mu_sa, rows = ref_halfspaces(mdp, w)
    bec = behavioural_equivalence_class(mdp, w)
    assert torch.equal(bec.expert.optimal, torch.as_tensor(opt))
    assert torch.allclose(bec.mu_sa, torch.as_tensor(mu_sa), atol=1e-9)
    got = list(zip(bec.raw.state.tolist(), bec.raw.action.tolist(), bec.raw.other.tolist()))
    assert got == [(s, a, b) for s, a, b, _ in rows]
    assert torch.allclose(bec.raw.vectors, torch.as_tensor(np.array([v for *_, v in rows])), atol=1e-9)


def test_car_world_halfspaces_with_ties_match_loop_reference():
    world = make_car_world(0, sparse=False)
    opt, mu_sa, rows = ref_halfspaces(world.mdp, world.true_weights)
    # Ties: in column a, `left` and `straight` lead to the same cell.
    assert (opt.sum(1) > 1).any()
    bec = behavioural_equivalence_class(world.mdp, world.true_weights)
    assert torch.equal(bec.expert.optimal, torch.as_tensor(opt))
    assert torch.allclose(bec.mu_sa, torch.as_tensor(mu_sa), atol=1e-9)
    ref = {(s, a, b): v for s, a, b, v in rows if np.linalg.norm(v) > 1e-10}
    got = dict(zip(zip(bec.raw.state.tolist(), bec.raw.action.tolist(), bec.raw.other.tolist()), bec.raw.vectors))
    assert got.keys() == ref.keys()
    assert all(torch.allclose(got[k], torch.as_tensor(ref[k]), atol=1e-9) for k in ref)


@pytest.mark.parametrize("slip", [0.0, 0.1])
def test_sparse_and_dense_car_world_agree(slip):
    sparse, dense = make_car_world(0, slip=slip), make_car_world(0, slip=slip, sparse=False)
    a = behavioural_equivalence_class(sparse.mdp, sparse.true_weights)
    b = behavioural_equivalence_class(dense.mdp, dense.true_weights)
    assert torch.allclose(a.mu_sa, b.mu_sa, atol=1e-12)
    assert torch.allclose(a.unique, b.unique) and torch.equal(a.essential, b.essential)


def test_q_feature_expectations_average_to_the_policy_mu():
    mdp, w = random_mdp(3)
    pi = torch.softmax(torch.randn(mdp.num_states, mdp.num_actions, generator=torch.Generator().manual_seed(0)), -1)
    mu_sa = q_feature_expectations(mdp, pi)
    from torch_aitl.evaluation import feature_expectations

    assert torch.allclose((pi[..., None] * mu_sa).sum(1), feature_expectations(mdp, pi) * mdp.nonterminal[:, None])
    assert (mu_sa[mdp.terminal] == 0).all()


def test_true_weights_lie_in_the_class():
    world = make_car_world(0)
    bec = behavioural_equivalence_class(world.mdp, world.true_weights)
    margins = bec.unique @ world.true_weights
    assert (margins > 0).all()  # non-optimal actions are strictly worse


# ---------------------------------------------------------------- dedup, redundancy
def test_deduplicate_matches_loop():
    g = torch.Generator().manual_seed(0)
    base = torch.randn(6, 3, generator=g)
    rows = torch.cat([base, 2.5 * base[[1, 3]], base[[0]] + 1e-12, torch.randn(2, 3, generator=g)])
    unique, group = deduplicate(rows)
    unit = (rows / rows.norm(dim=-1, keepdim=True)).tolist()
    reps, ref_group = [], []
    for u in unit:
        for k, r in enumerate(reps):
            if np.linalg.norm(np.subtract(u, unit[r])) <= 1e-8:
                ref_group.append(k)
                break
        else:
            reps.append(len(ref_group))
            ref_group.append(len(reps) - 1)
    assert group.tolist() == ref_group
    assert torch.allclose(unique, torch.tensor([unit[r] for r in reps]))
    assert unique.shape[0] == 8


def test_deduplicate_tolerance_across_grid_cells():
    # Pairs 0.4 tol apart merge wherever they fall on the sorting grid; pairs 3 tol apart do not.
    tol = 1e-8
    g = torch.Generator().manual_seed(3)
    base = torch.nn.functional.normalize(torch.randn(40, 3, generator=g), dim=-1)
    step = torch.randn(40, 3, generator=g)
    step = torch.nn.functional.normalize(step - (step * base).sum(-1, keepdim=True) * base, dim=-1)  # tangent
    near = torch.nn.functional.normalize(base + 0.4 * tol * step, dim=-1)
    far = torch.nn.functional.normalize(base + 3 * tol * step, dim=-1)
    unique, group = deduplicate(torch.cat([base, near]), tol=tol)
    assert unique.shape[0] == 40 and torch.equal(group[40:], group[:40])
    unique, _ = deduplicate(torch.cat([base, far]), tol=tol)
    assert unique.shape[0] == 80


def _cone_vectors(seed, n, d):
    rng = np.random.default_rng(seed)
    w0 = rng.normal(size=d)
    v = rng.normal(size=(n, d))
    v *= np.sign(v @ w0)[:, None]  # every half-space contains w0: the class has an interior
    return torch.as_tensor(v / np.linalg.norm(v, axis=1, keepdims=True))


@pytest.mark.parametrize("seed,n,d", [(0, 10, 2), (1, 12, 3), (2, 20, 4), (3, 6, 3)])
def test_remove_redundant_against_farkas(seed, n, d):
    unit = _cone_vectors(seed, n, d)
    keep = remove_redundant(unit).numpy()
    A = unit.numpy()
    kept = A[keep]
    assert all(in_cone(A[j], kept) for j in np.nonzero(~keep)[0])  # what was removed is implied
    for i in np.nonzero(keep)[0]:  # what was kept is needed
        others = A[keep & (np.arange(n) != i)]
        assert not in_cone(A[i], others)


def test_remove_redundant_brute_force_in_the_plane():
    """d = 2: the class is an arc of directions; sample it densely, with and without each half-space."""
    unit = _cone_vectors(5, 9, 2)
    keep = remove_redundant(unit)
    theta = torch.linspace(0, 2 * math.pi, 200_001, dtype=torch.float64)
    W = torch.stack([theta.cos(), theta.sin()], -1)
    s = W @ unit.T  # (G, n)
    feasible = lambda m: (s[:, m] >= 0).all(-1)  # noqa: E731
    assert torch.equal(feasible(keep), feasible(torch.ones_like(keep)))
    for i in keep.nonzero().reshape(-1).tolist():
        less = keep.clone()
        less[i] = False
        assert (feasible(less) & ~feasible(keep)).any()


def test_tiny_mdp_irredundant_set_against_farkas():
    for seed in range(4):
        mdp, w = random_mdp(seed, S=8, d=3)
        bec = behavioural_equivalence_class(mdp, w)
        A, keep = bec.unique.numpy(), bec.essential.numpy()
        assert keep.any()
        assert all(in_cone(A[j], A[keep]) for j in np.nonzero(~keep)[0])
        for i in np.nonzero(keep)[0]:
            assert not in_cone(A[i], A[keep & (np.arange(len(A)) != i)])


# ------------------------------------------------------------------ set cover
@pytest.mark.parametrize("seed", range(6))
def test_greedy_set_cover_matches_loop_and_bounds_optimum(seed):
    rng = np.random.default_rng(seed)
    cover = rng.random((9, 12)) < 0.25
    cover[:, 11] = False  # an element nobody covers
    picks, covered = greedy_set_cover(torch.as_tensor(cover))
    ref_picks, ref_covered = ref_greedy(cover)
    assert picks.tolist() == ref_picks
    assert set(covered.nonzero().reshape(-1).tolist()) == ref_covered == set(np.nonzero(cover.any(0))[0])
    need = cover.any(0)
    best = next(k for k in range(cover.shape[0] + 1)
                for sub in itertools.combinations(range(cover.shape[0]), k)
                if (cover[list(sub)].any(0) | ~need).all())
    h = sum(1 / i for i in range(1, int(cover.sum(1).max()) + 1))  # the greedy bound H(max set size)
    assert best <= len(ref_picks) <= best * h + 1e-9


def test_greedy_set_cover_rejects_non_bool():
    with pytest.raises(ValueError, match="bool"):
        greedy_set_cover(torch.ones(2, 3))


def test_coverage_matches_loop():
    world = make_car_world(1)
    mdp = world.mdp
    bec = behavioural_equivalence_class(mdp, world.true_weights)
    demos = candidate_demonstrations(mdp, bec.expert.policy, (~mdp.terminal).nonzero().reshape(-1)[::7],
                                     horizon=10, per_start=2, generator=torch.Generator().manual_seed(0))
    got = coverage(mdp, bec, demos)
    ess = bec.essential.nonzero().reshape(-1).tolist()
    raw = list(zip(bec.raw.state.tolist(), bec.raw.action.tolist(), bec.group.tolist()))
    for n in range(len(demos)):
        L = int(demos.lengths[n])
        pairs = set(zip(demos.states[n, :L].tolist(), demos.actions[n, :L].tolist()))
        groups = {g for s, a, g in raw if (s, a) in pairs}
        assert got[n].tolist() == [u in groups for u in ess]


# --------------------------------------------------------------- car world, learner
@pytest.mark.parametrize("starts", ["initial", "all"])
def test_car_world_scot_set_teaches_the_whole_class(starts):
    world = make_car_world(0)
    res = scot(world.mdp, world.true_weights, starts=starts, per_start=2)
    assert res.uncovered == 0
    # Farkas: the half-spaces the SCOT demonstrations imply (all of them, not only irredundant
    # ones) imply every irredundant half-space of the expert's class.
    implied = implied_halfspaces(world.mdp, res.bec, res.demos).any(0).numpy()
    U = res.bec.unique.numpy()
    assert all(in_cone(c, U[implied]) for c in res.bec.constraints.numpy())
    # Every pick adds a half-space the earlier ones did not cover.
    seen = torch.zeros(res.cover.shape[1], dtype=torch.bool)
    for p in res.picks.tolist():
        assert (res.cover[p] & ~seen).any()
        seen |= res.cover[p]


def test_car_world_scot_teaches_the_learner_better_than_random_sets():
    world = make_car_world(0)
    out = scot_experiment(world.mdp, world.true_weights, starts="all", random_sets=5, seed=0, learner_iters=300)
    assert out["set_size"] == len(out["picks"]) and len(out["random_disagreement"]) == 5
    # Fixed seeds: deterministic. SCOT's set is no worse than any random set of its size, and
    # better than their mean (on this world SCOT's learner matches the expert's greedy policy).
    assert out["scot_disagreement"] <= min(out["random_disagreement"])
    assert out["scot_disagreement"] < out["random_disagreement_mean"]
    assert out["scot_value_gap"] < out["random_value_gap_mean"]


def test_disagreement_ties_and_extremes():
    mdp, w = toy_mdp()
    ex = hard_expert(mdp, w)
    assert float(greedy_disagreement(mdp, ex.policy, ex.optimal)) == 0.0
    uniform = torch.full((mdp.num_states, mdp.num_actions), 1 / 3)
    # A learner tied between all actions is wrong at the 3 choice states and right at the 5
    # one-step states (every action is optimal there): 3 of 8 non-terminal states.
    assert float(greedy_disagreement(mdp, uniform, ex.optimal)) == pytest.approx(3 / 8)


def test_value_gap_batched_equals_one_at_a_time():
    world = make_car_world(0)
    ex = hard_expert(world.mdp, world.true_weights)
    lam = torch.randn(3, 10, generator=torch.Generator().manual_seed(1))
    gaps, _ = value_gap(world.mdp, lam, world.true_weights, ex.V)
    for k in range(3):
        g, _ = value_gap(world.mdp, lam[k], world.true_weights, ex.V)
        assert torch.allclose(gaps[k], g)
    g_star, _ = value_gap(world.mdp, 1e3 * world.true_weights, world.true_weights, ex.V)
    assert abs(float(g_star)) < 1e-6 and (gaps > 0).all()


def test_bad_input():
    world = make_car_world(0)
    with pytest.raises(ValueError, match="weights"):
        scot(world.mdp, torch.ones(3))
    with pytest.raises(TypeError, match="weights"):
        scot(world.mdp, [1.0] * 10)
    with pytest.raises(ValueError, match="starts"):
        scot(world.mdp, world.true_weights, starts="some")
    with pytest.raises(ValueError, match="horizon"):
        scot(world.mdp, world.true_weights, horizon=0)
    with pytest.raises(ValueError, match="per_start"):
        scot(world.mdp, world.true_weights, per_start=0)
    with pytest.raises(ValueError, match="nothing to teach"):  # w = 0: every action optimal everywhere
        scot_experiment(world.mdp, torch.zeros(10), random_sets=1)


def test_scot_makes_no_device_less_tensors():
    """Device hygiene (as tests/test_devices.py): every factory call in scot.py names a device."""
    import traceback

    from torch.overrides import TorchFunctionMode

    factories = {torch.zeros, torch.ones, torch.empty, torch.full, torch.arange, torch.eye, torch.tensor,
                 torch.as_tensor, torch.rand, torch.randn, torch.randint, torch.randperm, torch.linspace}
    seen = []

    class Watch(TorchFunctionMode):
        def __torch_function__(self, func, types, args=(), kwargs=None):
            kwargs = kwargs or {}
            if func in factories and kwargs.get("device") is None:
                frame = traceback.extract_stack()[-2]
                if frame.filename.endswith("torch_aitl/scot.py"):
                    seen.append(f"{frame.lineno}: {frame.line}")
            return func(*args, **kwargs)

    world = make_car_world(0)
    with Watch():
        scot_experiment(world.mdp, world.true_weights, random_sets=1, learner_iters=5)
        deduplicate(torch.zeros(0, 3))
        greedy_set_cover(torch.zeros(0, 2, dtype=torch.bool))
    assert not seen, seen


# --------------------------------------------------------------------------- the command line
def test_run_config_is_scot_experiment_on_the_configured_world(tmp_path):
    import json

    from torch_aitl.scot import run_config

    cfg = {"env": {"name": "car", "layout_seed": 1, "rows": 4}, "starts": "all", "random_sets": 2, "learner_iters": 30}
    summary = run_config(cfg, str(tmp_path))
    world = make_car_world(1, rows=4)
    ref = scot_experiment(world.mdp, world.true_weights, starts="all", random_sets=2, learner_iters=30)
    for k in ("set_size", "pool_size", "irredundant", "scot_disagreement", "random_value_gap", "picks"):
        assert summary[k] == pytest.approx(ref[k]), k
    assert json.loads((tmp_path / "summary.json").read_text())["set_size"] == ref["set_size"]
    assert "| car layout 1 | all |" in (tmp_path / "table.md").read_text()


def test_run_config_on_a_registered_world_known_only_by_the_protocol(tmp_path):
    """Any world of the env group: a schema registered with config.register_env, building the toy MDP."""
    from dataclasses import dataclass

    from torch_aitl import config
    from torch_aitl.envs.base import WorldBase
    from torch_aitl.scot import run_config

    class ToyWorld(WorldBase):
        def __init__(self):
            self.mdp, self.true_weights = toy_mdp()
            self.feature_names, self.num_tasks = ("x", "y"), 1

        def task_starts(self, tasks):
            return torch.arange(3).repeat(len(tasks))

        def true_reward(self):
            return self.true_weights @ self.mdp.features_masked.T

    @dataclass
    class ToyEnvConfig(config.EnvConfig):
        name: str = config.opt("scot_toy", config.string, "the hand-built toy of this file")

        def build(self, *, dtype, device):
            return ToyWorld()

    config.register_env(ToyEnvConfig)
    try:
        summary = run_config({"env": {"name": "scot_toy"}, "random_sets": 1, "learner_iters": 20})
    finally:
        config.ENVS.pop("scot_toy")
    mdp, w = toy_mdp()
    assert summary["set_size"] == scot(mdp, w).picks.numel() and summary["states"] == mdp.num_states


def test_command_line_writes_its_table_and_refuses_bad_values(tmp_path):
    import json
    import os
    import subprocess
    import sys

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = {**os.environ, "PYTHONPATH": root}
    base = [sys.executable, "-m", "torch_aitl.app.scot", f"hydra.run.dir={tmp_path}"]
    ok = subprocess.run(base + ["env.rows=3", "random_sets=1", "learner_iters=10"], env=env, capture_output=True,
                        text=True, timeout=300)
    assert ok.returncode == 0, ok.stderr
    assert json.loads((tmp_path / "summary.json").read_text())["config"]["env"]["rows"] == 3
    bad = subprocess.run(base + ["per_start=0"], env=env, capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "per_start" in bad.stderr
    from torch_aitl.scot import run_config

    with pytest.raises(ValueError, match="linear in the features"):
        run_config({"env": {"name": "car_nonlinear"}})
    with pytest.raises(ValueError, match="starts"):
        run_config({"starts": "lanes"})


# ------------------------------------------------------------------- worlds with cycles, any env
def cyclic_grid():
    """A 4 x 4 gridworld with cycles (no goal), one-hot features, and weights with a strict optimum."""
    from torch_aitl.envs import make_gridworld

    g = make_gridworld(4, features="onehot", num_features=4, slip=0.1, gamma=0.9, seed=0)
    return g.mdp, torch.tensor([1.0, -0.5, 0.2, -1.0], dtype=torch.float64)


def test_scot_experiment_on_a_gridworld_with_cycles():
    mdp, w = cyclic_grid()
    assert mdp.depth is None
    out = scot_experiment(mdp, w, horizon=12, random_sets=2, learner_iters=40)
    res = scot(mdp, w, horizon=12)
    assert out["set_size"] == res.picks.numel() > 0 and out["uncovered"] == res.uncovered == 0
    implied = implied_halfspaces(mdp, res.bec, res.demos).any(0).numpy()
    U = res.bec.unique.numpy()
    assert all(in_cone(c, U[implied]) for c in res.bec.constraints.numpy())
    assert 0 <= out["scot_disagreement"] <= 1 and len(out["random_disagreement"]) == 2
    # Without a horizon: the one after which gamma^H <= 1e-3.
    assert len(scot(mdp, w).pool[0].actions[0]) == math.ceil(math.log(1e-3) / math.log(0.9))


def test_fit_learner_on_a_world_with_cycles_meets_its_optimality_condition():
    """KKT of max L(lam) on the ball, with the gradient of the likelihood by autograd through soft VI:
    either grad L = 0 inside, or grad L = c lam (c >= 0) on the sphere."""
    from torch_aitl.demonstrations import discounted_feature_counts
    from torch_aitl.planning import soft_value_iteration
    from torch_aitl.scot import fit_learner

    mdp, w = cyclic_grid()
    demos = scot(mdp, w, horizon=12).demos
    radius = 3.0
    lam = fit_learner(mdp, demos, radius=radius, lr=0.5, iters=400)
    assert lam.shape == (mdp.num_features,)
    x = lam.clone().requires_grad_(True)
    V = soft_value_iteration(mdp, x @ mdp.features_masked.T).V
    mu = discounted_feature_counts(mdp, demos)
    (x @ mu.T - V[demos.start_states]).mean().backward()
    g = x.grad
    if lam.norm() < radius * (1 - 1e-6):
        assert g.norm() < 1e-4
    else:
        c = (g @ lam) / (lam @ lam)
        assert c >= 0 and (g - c * lam).norm() < 1e-4 * max(1.0, float(g.norm()))


def write_grid_npz(path):
    """The 3 x 3 grid of tests/test_cli_worlds.py (cycles, slip 0.1) with its true weights."""
    from torch_aitl.mdp_io import save_mdp

    n, moves = 3, ((-1, 0), (0, 1), (1, 0), (0, -1), (0, 0))
    T = np.zeros((n * n, 5, n * n))
    for s in range(n * n):
        r, c = divmod(s, n)
        for a in range(5):
            for b, (dr, dc) in enumerate(moves):
                T[s, a, min(max(r + dr, 0), n - 1) * n + min(max(c + dc, 0), n - 1)] += 0.9 if a == b else 0.025
    phi = np.zeros((n * n, 2))
    phi[8, 0], phi[[3, 4], 1] = 1.0, 1.0
    p0 = np.zeros(n * n)
    p0[[0, 2, 6]] = 1 / 3
    save_mdp(path, TabularMDP(T, phi, 0.9, p0, dtype=torch.float64))
    with np.load(path) as f:
        arrays = dict(f)
    np.savez(path, **arrays, true_weights=np.array([1.0, -1.0]))
    return path


def test_command_line_on_an_npz_world_and_a_gym_world(tmp_path):
    """env=npz and env=gym imply train.py's init_tasks and learner.radius: SCOT's config must take them."""
    import json
    import os
    import subprocess
    import sys

    from torch_aitl.envs.tabular import TabularWorld

    path = write_grid_npz(tmp_path / "grid.npz")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = {**os.environ, "PYTHONPATH": root}
    base = [sys.executable, "-m", "torch_aitl.app.scot"]
    ok = subprocess.run(base + [f"hydra.run.dir={tmp_path / 'npz'}", "env=npz", f"env.path={path}", "random_sets=1",
                                "learner_iters=5"], env=env, capture_output=True, text=True, timeout=300)
    assert ok.returncode == 0, ok.stderr
    summary = json.loads((tmp_path / "npz" / "summary.json").read_text())
    world = TabularWorld.from_npz(path)
    res = scot(world.mdp, world.true_weights, horizon=world.horizon)
    assert summary["set_size"] == res.picks.numel() and summary["picks"] == res.picks.tolist()
    # A command-line value for a key SCOT does not have is still refused.
    bad = subprocess.run(base + [f"hydra.run.dir={tmp_path / 'bad'}", "env=npz", f"env.path={path}", "init_tasks=[0]"],
                         env=env, capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "init_tasks" in bad.stderr
    pytest.importorskip("gymnasium")
    gym = subprocess.run(base + [f"hydra.run.dir={tmp_path / 'gym'}", "env=gym", "env.id=FrozenLake-v1"], env=env,
                         capture_output=True, text=True, timeout=300)
    # FrozenLake pays its reward on (s, a): not linear in the state features, refused in one line.
    assert gym.returncode == 2 and "linear in the features" in gym.stderr
    assert len(gym.stderr.strip().splitlines()) == 1, gym.stderr


def test_paper_preset_composes_to_the_papers_settings():
    from torch_aitl.app.config import compose
    from torch_aitl.config import load_scot_config

    c = load_scot_config(compose(["experiment=scot_paper"], config_name="scot"))
    assert (c.env.name, c.env.size, c.env.features, c.env.gamma) == ("random_grid", 9, 8, 0.95)
    assert (c.starts, c.horizon, c.learner, c.alpha, c.birl_q, c.worlds) == ("all", 1, "birl", 100.0, "hard", 20)


def test_run_config_over_several_worlds_with_the_birl_learner():
    from torch_aitl.envs.random_grid import make_random_grid
    from torch_aitl.scot import run_config

    cfg = {"env": {"name": "random_grid", "size": 4, "features": 3, "seed": 5}, "starts": "all", "horizon": 1,
           "learner": "birl", "random_sets": 2, "worlds": 2}
    summary = run_config(cfg)
    assert len(summary["per_world"]) == 2
    for k, out in enumerate(summary["per_world"]):
        world = make_random_grid(4, 3, seed=5 + k)
        res = scot(world.mdp, world.true_weights, horizon=1, starts="all")
        assert out["picks"] == res.picks.tolist() and out["learner"] == "birl"
        assert 0 <= out["scot_disagreement"] <= 1
    assert summary["mean"]["scot_disagreement"] == pytest.approx(
        np.mean([o["scot_disagreement"] for o in summary["per_world"]]))
    assert "| 2 |" in summary["table"]
    with pytest.raises(ValueError, match="worlds"):
        run_config({"worlds": 2})  # the car world has no env.seed


def test_of_equivalent_halfspaces_the_later_stays():
    """With e1 and -e1 kept (w_1 = 0), (1, 1)/sqrt2 and (-1, 1)/sqrt2 both say w_2 >= 0: the first is
    tested while the later still implies it, so it goes (as Brown's code)."""
    r = 1 / math.sqrt(2)
    keep = remove_redundant(torch.tensor([[1.0, 0], [-1, 0], [r, r], [-r, r]], dtype=torch.float64))
    assert keep.tolist() == [True, True, False, True]
