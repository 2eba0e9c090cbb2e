"""torch-aitl against imitation's finite-horizon MCE-IRL on imitation's and seals' tabular MDPs.

Run with the imitation venv's python (benchmarks/setup_imitation.sh), the repository on the path:

    PYTHONPATH=. /path/to/venv-imitation/bin/python -m benchmarks.imitation_agreement [--quick] [--json OUT]

For every environment (seals' tabular diagnostics and imitation's random MDPs) and discount
(0.5, 0.9, 0.99, 1.0) it compares ``mce_partition_fh``'s ``V``, ``Q`` and time-indexed policy and
``mce_occupancy_measures``'s ``D`` and ``Dcum`` with ``soft_value_iteration(..., horizon=H)`` and
``finite_horizon_occupancy`` on the MDP that :func:`torch_aitl.interop.mdp_from_tabular_model`
reads from the same environment, and prints the largest absolute differences. It then samples
expert demonstrations, writes them with ``imitation.data.serialize.save`` (HuggingFace format),
reads them back with :func:`torch_aitl.interop.demonstrations_from_imitation` and fits them with
``fit_reward(horizon=H)``: the fitted policy's feature expectations must equal the
demonstrations' (the MCE optimality condition).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
import warnings

import numpy as np
import torch

SEALS_IDS = ("seals/CliffWorld7x4-v0", "seals/CliffWorld15x6XY-v0", "seals/Random-v0", "seals/Branching-v0", "seals/EarlyTermPos-v0",
             "seals/EarlyTermNeg-v0", "seals/InitShiftTrain-v0", "seals/InitShiftTest-v0", "seals/RiskyPath-v0")
GAMMAS = (0.5, 0.9, 0.99, 1.0)


def environments(quick: bool):
    import gymnasium as gym
    import seals  # noqa: F401  (registers the environments)
    from seals.diagnostics.random_trans import RandomTransitionEnv

    ids = SEALS_IDS[:2] if quick else SEALS_IDS
    for env_id in ids:
        made = gym.make(env_id)
        env = made.unwrapped
        if getattr(env, "horizon", None) is None:  # its episodes end by the time limit: that is its horizon
            env.horizon = made.spec.max_episode_steps
        yield env_id, env
    # imitation's test_mce_irl random MDPs: random transitions with branch factors, random observations
    for seed, (S, A, b, H) in enumerate([(5, 3, 2, 10), (12, 4, 3, 20)][:1 if quick else 2]):
        yield f"RandomTransition(S={S}, A={A}, branch={b}, H={H}, seed={seed})", RandomTransitionEnv(
            n_states=S, n_actions=A, branch_factor=b, horizon=H, random_obs=True, obs_dim=4, generator_seed=seed)


def compare(name, env, gamma):
    from imitation.algorithms.mce_irl import mce_occupancy_measures, mce_partition_fh

    from torch_aitl.evaluation import finite_horizon_occupancy
    from torch_aitl.interop import mdp_from_tabular_model
    from torch_aitl.planning import soft_value_iteration

    if np.asarray(env.reward_matrix).ndim != 1:
        return None  # mce_partition_fh takes state rewards only
    t0 = time.perf_counter()
    V_i, Q_i, pi_i = mce_partition_fh(env, discount=gamma)
    D_i, Dcum_i = mce_occupancy_measures(env, pi=pi_i, discount=gamma)
    t_imitation = time.perf_counter() - t0
    # imitation computes with the environment's (float32) tables as they are: read them unrenormalised
    tm = mdp_from_tabular_model(env, gamma=gamma, renormalize=False)
    t0 = time.perf_counter()
    sv = soft_value_iteration(tm.mdp, tm.reward, horizon=tm.horizon)
    D = finite_horizon_occupancy(tm.mdp, sv.policy, tm.mdp.initial)
    t_ours = time.perf_counter() - t0
    disc = gamma ** torch.arange(tm.horizon + 1, dtype=D.dtype)
    Dcum = (disc[:, None] * D).sum(0)
    err = {k: float(np.abs(a - b.numpy()).max()) for k, a, b in (
        ("V", V_i, sv.V), ("Q", Q_i, sv.Q), ("pi", pi_i, sv.policy), ("D", D_i, D), ("Dcum", Dcum_i, Dcum))}
    return {"env": name, "gamma": gamma, "S": tm.mdp.num_states, "A": tm.mdp.num_actions, "H": tm.horizon,
            **err, "seconds_imitation": t_imitation, "seconds_torch_aitl": t_ours}


def fit_from_imitation_files(name, env, gamma, n=200):
    from imitation.data import serialize

    from torch_aitl.demonstrations import discounted_feature_counts, sample_trajectories
    from torch_aitl.evaluation import feature_expectations
    from torch_aitl.fit import fit_reward
    from torch_aitl.learners import batch_mce_irl
    from torch_aitl.interop import demonstrations_from_imitation, mdp_from_tabular_model, to_imitation
    from torch_aitl.planning import soft_value_iteration

    tm = mdp_from_tabular_model(env, gamma=gamma)
    H = tm.horizon
    g = torch.Generator().manual_seed(0)
    expert = soft_value_iteration(tm.mdp, tm.reward, state_action=tm.reward.dim() == 2, horizon=H).policy
    starts = torch.multinomial(tm.mdp.initial, n, replacement=True, generator=g)
    demos = sample_trajectories(tm.mdp, expert, starts, horizon=H, time_indexed=True, generator=g)
    with tempfile.TemporaryDirectory() as tmp:
        serialize.save(f"{tmp}/trajs", to_imitation(demos))
        back = demonstrations_from_imitation(f"{tmp}/trajs", mdp=tm.mdp)
    assert torch.equal(back.states, demos.states) and torch.equal(back.actions, demos.actions)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # reported in the row instead
        res = fit_reward(tm.mdp, back, horizon=H, tol=1e-10, max_iter=2000)
    # the same objective by Newton's method (batch_mce_irl), each trajectory one row of feature counts
    t0 = time.perf_counter()
    counts = discounted_feature_counts(tm.mdp, back)
    lam = batch_mce_irl(tm.mdp, counts, back.start_states, method="newton", horizon=H)
    mu = feature_expectations(tm.mdp, soft_value_iteration(tm.mdp, tm.mdp.features_masked @ lam, horizon=H).policy,
                              horizon=H)
    newton_gap = float((counts.mean(0) - mu[back.start_states].mean(0)).abs().max())
    return {"env": name, "gamma": gamma, "demos": n, "d": tm.mdp.num_features, "converged": res.converged,
            "iterations": res.iterations, "mu_gap": float((res.mu_fit - res.mu_demo).abs().max()),
            "seconds": res.seconds, "newton_mu_gap": newton_gap, "newton_seconds": time.perf_counter() - t0}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="two seals environments and one random MDP")
    p.add_argument("--json", help="write the rows here")
    args = p.parse_args(argv)
    torch.set_default_dtype(torch.float64)
    rows, fits = [], []
    for name, env in environments(args.quick):
        for gamma in GAMMAS:
            row = compare(name, env, gamma)
            if row is None:
                print(f"{name}: reward_matrix is not a state reward; mce_partition_fh does not apply, skipped")
                break
            rows.append(row)
            print(f"{name:52s} gamma={gamma:<5} S={row['S']:<3} H={row['H']:<3} max|dV|={row['V']:.1e} "
                  f"max|dQ|={row['Q']:.1e} max|dpi|={row['pi']:.1e} max|dD|={row['D']:.1e} max|dDcum|={row['Dcum']:.1e} "
                  f"({row['seconds_imitation'] * 1e3:.1f} ms vs {row['seconds_torch_aitl'] * 1e3:.1f} ms)")
        for gamma in ((1.0,) if args.quick else (0.9, 1.0)):
            if np.asarray(env.reward_matrix).ndim == 1:
                fit = fit_from_imitation_files(name, env, gamma)
                fits.append(fit)
                print(f"{name:52s} gamma={gamma:<5} fit from imitation files (d={fit['d']}): fit_reward converged="
                      f"{fit['converged']} max|mu_fit - mu_demo|={fit['mu_gap']:.1e} ({fit['iterations']} iterations, "
                      f"{fit['seconds']:.2f} s); Newton {fit['newton_mu_gap']:.1e} ({fit['newton_seconds']:.2f} s)")
    worst = max(max(r[k] for k in ("V", "Q", "pi", "D", "Dcum")) for r in rows)
    worst_fit = max(min(f["mu_gap"], f["newton_mu_gap"]) for f in fits) if fits else 0.0
    print(f"largest difference from imitation: {worst:.1e}; largest fitted feature gap: {worst_fit:.1e}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"agreement": rows, "fits": fits, "worst": worst, "worst_fit": worst_fit}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
