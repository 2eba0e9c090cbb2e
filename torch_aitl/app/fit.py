"""``aitl-fit`` (``python -m torch_aitl.app.fit``): fit a reward to demonstrations from the command line.

``aitl-fit env=npz env.path=M.npz demos=D.npz``: the packaged ``conf/fit.yaml`` selects the
``env`` and ``reward`` groups of :mod:`torch_aitl.config`, :class:`FitAppConfig` holds the rest
(:class:`~torch_aitl.fit.FitOptions`, the ``fit`` section, is where
:func:`~torch_aitl.fit.fit_reward`'s defaults live). :func:`write_fit_outputs` writes a fit's
``reward.npz``, ``metrics.csv``, ``summary.json``, TensorBoard scalars and, on a grid world, a
figure of the learned reward and greedy policy. docs/own-mdp-cli.md has every key.
"""

from __future__ import annotations

import csv
import json
import os
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
import torch

from ..checks import ConfigError, boolean, fail, integer, mapping_of, number, one_of, opt, string
from ..config import DTYPES, NeuralRewardConfig, build_section, check_device, load_group
from ..envs.tabular_config import NpzEnvConfig, required
from ..fit import ADVICE, HISTORY_COLUMNS, FitOptions, FitResult, fit_reward
from ..irl_benchmark import fit_evd
from ..mdp import Tensor
from .cli import hydra_command, register_help
from .config import register
from .rundir import hold_output_dir, register_resolvers

__all__ = ["DEMO_FORMATS", "FitLoggingConfig", "FitAppConfig", "load_fit_config", "read_demos", "fit_horizon", "run_fit",
           "write_fit_outputs", "main"]

_COLUMNS = HISTORY_COLUMNS
#: The demonstration files ``aitl-fit`` reads (``demos_format``).
DEMO_FORMATS = ("auto", "aitl", "imitation", "episodes")


@dataclass
class FitLoggingConfig:
    tensorboard: bool = opt(True, boolean, "TensorBoard scalars in tensorboard/")
    figures: bool = opt(True, boolean, "fit.png on grid worlds")
    progress: bool = opt(True, boolean, "tqdm progress bar")


@dataclass
class FitEvalConfig:
    transfer_worlds: int = opt(0, integer(0), "EVD also on this many fresh layouts (env=objectworld / binaryworld)")


@dataclass
class FitAppConfig:
    """``aitl-fit``: the world (group ``env``), the reward (group ``reward``: ``linear``,
    or ``mlp`` / ``custom``, whose ``model`` and ``init_seed`` are used), the demonstrations, the fit."""

    env: Any = None  # an EnvConfig, chosen by name (torch_aitl.config.ENVS)
    reward: Any = None  # a RewardConfig (torch_aitl.config.REWARDS)
    demos: str = opt("???", required("the demonstrations' file (demos=D.npz)"),
                     "the demonstrations' file, in the format demos_format names (mandatory)")
    demos_format: str = opt("auto", one_of(DEMO_FORMATS),
                            "auto (from the file) | aitl: save_demonstrations' .npz | imitation: imitation's "
                            "trajectories (serialize.save's directory, .npz or pickle) | episodes: an .npz of "
                            "(obs, acts) episodes (torch_aitl.interop.demonstrations_from_episodes)")
    fit: FitOptions = field(default_factory=FitOptions)
    irl: str = opt("mce_irl", one_of(("mce_irl", "birl")), "mce_irl: the fit section's MCE-IRL | birl: Bayesian IRL "
                   "of the demonstrations' (s, a) pairs (torch_aitl.birl; linear state rewards, any length)")
    alpha: float = opt(100.0, number(0, lo_open=True, what="a positive finite rationality"), "irl=birl: rationality")
    logging: FitLoggingConfig = field(default_factory=FitLoggingConfig)
    eval: FitEvalConfig = field(default_factory=FitEvalConfig)
    device: str = opt("cpu", string, "cpu | cuda[:N]")
    dtype: str = opt("float64", one_of(DTYPES), "float64 | float32")
    threads: int = opt(1, integer(1, what="torch intra-op threads"), "torch intra-op threads")
    overwrite: bool = opt(False, boolean, "replace what the output directory already holds (deleted first)")


# -------------------------------------------------------------------------------- outputs


def write_fit_outputs(out_dir: str | os.PathLike, result: FitResult, world: Any = None, *,
                      tensorboard: bool = True, figure: bool = True, evd: dict | None = None) -> dict[str, str]:
    """Write a fit's files into ``out_dir`` (created if needed); returns ``{kind: path}`` of what was written.

    * ``reward.npz``: ``reward`` ``(S,)`` or ``(S, A)`` always, ``weights`` ``(d,)`` for a linear
      reward, ``policy`` ``(S, A)``;
    * ``metrics.csv``: ``iteration, objective, log_likelihood, mu_gap, grad_norm``, one row per iteration;
    * ``summary.json``: the settings, the final row, convergence (``converged``, ``stopped``:
      why, ``grad_norm``: the last gradient norm, and ``advice``: what to try when unconverged),
      the horizon, sizes and (with a ``world`` whose feature names match the weights) the
      weights by feature name; with ``evd`` (:func:`torch_aitl.irl_benchmark.fit_evd`), the
      expected value difference;
    * ``tensorboard/``: the same scalars (skipped when ``tensorboard`` is False or not installed);
    * ``fit.png``: the learned reward (``max_a r(s, a)`` for a state-action reward) over the
      grid with the greedy action of every non-terminal cell, when ``world.grid_shape`` is set
      and ``figure`` is True (matplotlib, imported only then).
    """
    os.makedirs(out_dir, exist_ok=True)
    written: dict[str, str] = {}
    arrays = {"reward": result.reward.cpu().numpy(), "policy": result.policy.cpu().numpy()}
    if result.weights is not None:
        arrays["weights"] = result.weights.cpu().numpy()
    path = os.path.join(out_dir, "reward.npz")
    np.savez(path, **arrays)
    written["reward"] = path

    path = os.path.join(out_dir, "metrics.csv")
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=_COLUMNS)
        writer.writeheader()
        for row in result.history:
            writer.writerow({k: row[k] for k in _COLUMNS})
    written["metrics"] = path

    mdp = getattr(world, "mdp", None)
    summary: dict[str, Any] = {
        "converged": result.converged, "stopped": result.stopped, "grad_norm": result.final["grad_norm"],
        "horizon": result.options.get("horizon"), "iterations": result.iterations, "seconds": result.seconds,
        "final": {k: result.final[k] for k in _COLUMNS[1:]}, "options": result.options,
        "state_action": result.state_action, "reward_shape": list(result.reward.shape),
        "mu_demo": result.mu_demo.tolist() if result.mu_demo.numel() <= 64 else None,
    }
    if not result.converged:
        summary["advice"] = ADVICE
    if world is not None:
        summary["world"] = getattr(world, "name", type(world).__name__)
        names = getattr(world, "feature_names", None)
        if result.weights is not None and names is not None and len(names) == result.weights.numel():
            summary["weights"] = dict(zip(names, result.weights.tolist()))
    if evd is not None:
        summary["evd"] = evd
    if mdp is not None:
        summary.update(states=mdp.num_states, actions=mdp.num_actions, features=mdp.num_features, gamma=mdp.gamma)
    path = os.path.join(out_dir, "summary.json")
    with open(path, "w") as f:
        json.dump(summary, f, indent=2)
    written["summary"] = path

    if tensorboard:
        from torch.utils.tensorboard import SummaryWriter

        path = os.path.join(out_dir, "tensorboard")
        with SummaryWriter(path) as writer:
            for row in result.history:
                for k in _COLUMNS[1:]:
                    writer.add_scalar(f"fit/{k}", float(row[k]), row["iteration"])
        written["tensorboard"] = path

    grid = getattr(world, "grid_shape", None)
    if figure and grid is not None:
        written["figure"] = _draw_grid(os.path.join(out_dir, "fit.png"), result, world)
    return written


def _draw_grid(path: str, result: FitResult, world: Any) -> str:
    """The learned reward as a heat map over the grid, greedy actions as arrows."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows, cols = world.grid_shape
    n = rows * cols
    r = result.reward.amax(-1) if result.state_action else result.reward
    heat = r[:n].cpu().numpy().reshape(rows, cols)
    best = result.policy[:n].argmax(-1).cpu().numpy()
    terminal = world.mdp.terminal[:n].cpu().numpy()
    names = getattr(world, "action_names", None)
    fig, ax = plt.subplots(figsize=(max(3.0, 0.5 * cols + 1.5), max(2.5, 0.5 * rows + 0.8)))
    im = ax.imshow(heat, cmap="viridis")
    fig.colorbar(im, ax=ax, label="max_a r(s, a)" if result.state_action else "r(s)")
    for s in range(n):
        if terminal[s]:
            continue
        label = names[best[s]] if names is not None else str(best[s])
        ax.text(s % cols, s // cols, label, ha="center", va="center", color="white", fontsize=9)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title("learned reward and greedy policy")
    fig.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(fig)
    return path


# ---------------------------------------------------------------------------- command line


def load_fit_config(cfg: Any) -> FitAppConfig:
    """The typed, checked :class:`FitAppConfig` of ``cfg`` (Hydra's composed config or a mapping),
    by :func:`torch_aitl.config.load_config`'s rules (group options by ``name``, unknown keys refused).

    Raises:
        ConfigError: the first invalid value, naming its key.
    """
    raw = mapping_of(cfg)
    implied: dict = {}
    env = load_group("env", raw.pop("env", None), "npz", implied)
    # What selecting env=npz / env=gym sets for train.py (init_tasks, learner.radius) means nothing to
    # a fit: Hydra composed it in; drop it where it is exactly what the option set.
    for over in implied.values():
        for k, v in over.items():
            if raw.get(k) == v:
                raw.pop(k)
    reward = load_group("reward", raw.pop("reward", None), "linear", implied)
    c = build_section(FitAppConfig, raw, "")
    c.env, c.reward = env, reward
    demos = next(f for f in fields(FitAppConfig) if f.name == "demos")
    demos.metadata["check"]("demos", c.demos)  # mandatory: _build checks given values, not defaults
    if isinstance(env, NpzEnvConfig):
        env.check(expert=False)  # a fit needs no expert
    else:
        env.check()
    reward.check()
    if c.fit.features is not None and not c.fit.state_action:
        fail("fit.features", c.fit.features, "null unless fit.state_action=true (a state reward uses the world's features)")
    if reward.neural and c.fit.state_action:
        fail("fit.state_action", True, f"false with reward={reward.name} (a reward network gives state rewards)")
    check_device(c.device)
    return c


def _register_fit() -> None:
    from dataclasses import asdict

    from hydra.core.config_store import ConfigStore

    top = asdict(FitAppConfig())
    for g in ("env", "reward"):
        top.pop(g)
    ConfigStore.instance().store(name="fit_base", node=top)


def _load_features(path: str) -> Tensor:
    try:
        arr = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as err:
        raise ConfigError(f"fit.features={path!r} is invalid; expected a readable (S, A, d) .npy "
                          f"({type(err).__name__}: {err})") from None
    if not isinstance(arr, np.ndarray):
        raise ConfigError(f"fit.features={path!r} is invalid; expected a single (S, A, d) .npy array")
    return torch.from_numpy(arr)


def fit_horizon(c: FitAppConfig, world: Any) -> int | None:
    """The fit's horizon: ``fit.horizon`` (``null``: the world's own finite horizon, ``world.finite_horizon``,
    which seals' environments have and other worlds do not; ``finite``: ``world.horizon``; ``infinite``: ``None``)."""
    h = c.fit.horizon
    if h is None:
        return getattr(world, "finite_horizon", None)
    if h == "infinite":
        return None
    if h == "finite":
        return int(world.horizon)
    return int(h)


def _format_of(path: str) -> str:
    """The format of a demonstrations file, from its layout (``demos_format=auto``)."""
    if os.path.isdir(path):
        return "imitation"  # serialize.save's HuggingFace directory
    try:
        with np.load(path, allow_pickle=False) as f:
            keys = set(getattr(f, "files", ()))
    except (OSError, ValueError):
        return "imitation"  # not a pickle-free .npz: imitation's old pickles (or unreadable: said there)
    if {"states", "actions", "lengths"} <= keys:
        return "aitl"
    if {"obs", "acts", "indices"} <= keys:
        return "imitation"
    return "episodes"


def read_demos(path: str, fmt: str, world: Any):
    """The demonstrations in ``path`` (format ``fmt``, one of :data:`DEMO_FORMATS`) for ``world``'s MDP,
    vector observations mapped to states by ``world.observations`` where the world has them (seals' POMDPs).

    Raises:
        ConfigError: naming ``demos``, for a file that cannot be read or is not in that format.
    """
    from ..demonstrations import load_demonstrations
    from ..interop import demonstrations_from_episodes, demonstrations_from_imitation

    if not os.path.exists(path):
        raise ConfigError(f"demos={path!r} is invalid; expected a readable file or directory of demonstrations "
                          "(no such file or directory)")
    fmt = _format_of(path) if fmt == "auto" else fmt
    mdp, obs = world.mdp, getattr(world, "observations", None)
    try:
        if fmt == "aitl":
            return load_demonstrations(path, mdp)
        read = demonstrations_from_imitation if fmt == "imitation" else demonstrations_from_episodes
        demos = read(path, observations=obs, mdp=mdp).to(mdp.device)
        demos.check(mdp)
        return demos
    except (OSError, ValueError, ImportError) as err:
        msg = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise ConfigError(f"demos={path!r} is invalid; expected {fmt} demonstrations for this world ({msg})") from None


def run_fit(c: FitAppConfig, out_dir: str) -> tuple[FitResult, dict[str, str]]:
    """Build the world, read the demonstrations, fit, write the outputs into ``out_dir``.

    The fit's warnings (:func:`~torch_aitl.fit.fit_reward` warns whenever it stops unconverged)
    are left to the caller: :attr:`FitResult.stopped` and ``summary.json`` say the same.
    """
    import warnings

    dtype = DTYPES[c.dtype]
    world = c.env.build(dtype=dtype, device=c.device)
    demos = read_demos(c.demos, c.demos_format, world)
    features = None if c.fit.features is None else _load_features(c.fit.features)
    reward = c.reward.model if c.reward.neural else "linear"
    seed = c.reward.init_seed if c.reward.neural else NeuralRewardConfig.init_seed
    bar = None
    if c.logging.progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=c.fit.max_iter, desc=f"fit ({c.fit.optimizer})", unit="it")

    def progress(row: dict[str, float]) -> None:
        if bar is not None:
            if row["iteration"] > 0:
                bar.update(1)
            bar.set_postfix(grad_norm=f"{row['grad_norm']:.2e}", ll=f"{row['log_likelihood']:.4g}")

    if c.irl == "birl":  # Bayesian IRL (torch_aitl/birl.py): linear state rewards only
        if c.reward.neural or c.fit.state_action:
            raise ConfigError("irl=birl is invalid with a reward network or fit.state_action=true; expected "
                              "reward=linear fit.state_action=false (a linear state reward)")
        from ..birl import fit_birl_reward

        result = fit_birl_reward(world.mdp, demos, alpha=c.alpha)
        return result, write_fit_outputs(out_dir, result, world, tensorboard=c.logging.tensorboard,
                                         figure=c.logging.figures)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            result = fit_reward(world.mdp, demos, reward=reward, state_action=c.fit.state_action, features=features,
                                optimizer=c.fit.optimizer, l2=c.fit.l2, tol=c.fit.tol, max_iter=c.fit.max_iter,
                                lr=c.fit.lr, seed=seed, callback=progress, horizon=fit_horizon(c, world))
    finally:
        if bar is not None:
            bar.close()
    evd = None
    if fit_horizon(c, world) is None and not result.state_action and _knows_reward(world):  # EVD: discounted values
        evd = fit_evd(world, result.params, model=reward, seed=seed, transfer_worlds=c.eval.transfer_worlds)
    elif c.eval.transfer_worlds:
        raise ValueError("eval.transfer_worlds: needs a world whose true reward is known and a state reward; expected 0")
    written = write_fit_outputs(out_dir, result, world, tensorboard=c.logging.tensorboard, figure=c.logging.figures,
                                evd=evd)
    return result, written


def _knows_reward(world: Any) -> bool:
    """Whether ``world.true_reward()`` is a state reward (an ``.npz`` may carry none)."""
    try:
        return world.true_reward().dim() == 1
    except ValueError:
        return False


def main() -> None:
    """``aitl-fit env=npz env.path=M.npz demos=D.npz`` (conf/fit.yaml; docs/own-mdp-cli.md).

    Exit status 2 with one line on bad input (``error: <key>=<value> is invalid; expected ...``)
    and on a fit that diverges (``error: the fit diverged ...``, its outputs written); a fit that
    stops unconverged says so in one ``warning:`` line on stderr and exits 1 with
    ``fit.strict=true`` (0 otherwise). The last line printed says where the outputs are.
    """
    import sys

    import hydra
    from hydra.core.hydra_config import HydraConfig

    register()
    _register_fit()
    register_resolvers()
    register_help()

    @hydra.main(version_base="1.3", config_path="pkg://torch_aitl.conf", config_name="fit")
    def app(cfg) -> None:
        hc = HydraConfig.get()
        out_dir = hc.runtime.output_dir
        try:
            c = load_fit_config(cfg)
            lock = hold_output_dir(out_dir, cfg, hc, overwrite=c.overwrite, what="a fit")
            torch.set_num_threads(c.threads)
            result, _ = run_fit(c, out_dir)
        except (ConfigError, ValueError, TypeError) as err:
            print(f"error: {err}", file=sys.stderr)
            sys.exit(2)
        status = "converged" if result.converged else "stopped (not converged)"
        f = result.final
        print(f"fit {status} after {result.iterations} iterations: log-likelihood {f['log_likelihood']:.6g}, "
              f"||mu^D - mu^pi|| {f['mu_gap']:.3g}, grad norm {f['grad_norm']:.3g}")
        evd = json.load(open(os.path.join(out_dir, "summary.json"))).get("evd")
        if evd is not None:
            print(f"EVD {evd['train']:.4g} on the training world" + (
                f", {evd['transfer_mean']:.4g} ± {evd['transfer_se']:.2g} on {len(evd['transfer'])} transfer worlds"
                if "transfer" in evd else ""))
        print(f"outputs: {out_dir}")
        if result.stopped == "diverged":
            print(f"error: the fit diverged: the parameters' norm reached {float(result.params.norm()):.3g} after "
                  f"{result.iterations} iterations (no reward of this form matches the demonstrations' counts); "
                  f"set fit.l2 > 0 (outputs in {out_dir})", file=sys.stderr)
            sys.exit(2)
        if not result.converged:
            print(f"warning: the fit did not converge ({result.stopped}): gradient norm {f['grad_norm']:.3g} > "
                  f"fit.tol={c.fit.tol:g} after {result.iterations} iterations; {ADVICE}", file=sys.stderr)
            if c.fit.strict:
                sys.exit(1)
        lock.release()  # held while the fit wrote its directory (an exit above releases it with the process)

    hydra_command(app)


if __name__ == "__main__":
    main()
