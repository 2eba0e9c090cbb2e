"""seals' tabular environments as worlds: ``seals/CliffWorld7x4-v0``, ``seals/Random-v0``, the diagnostics.

:func:`seals_world` reads an environment's own tables (``transition_matrix``, ``reward_matrix``,
``initial_state_dist``; :func:`torch_aitl.interop.mdp_from_tabular_model`) into a
:class:`~torch_aitl.envs.tabular.TabularWorld`:

* the features are the environment's ``observation_matrix`` (what imitation's reward nets see:
  one-hot cells for ``CliffWorld*-v0``, ``(x, y)`` for ``CliffWorld*XY-v0``), else one-hot states;
  recorded vector observations map back to states through them (``world.observations``);
* the expert's reward is the environment's; ``true_weights`` when it is linear in the features
  (checked by least squares), else ``None`` (a linear learner is taught its best linear fit);
* the horizon is the environment's (``horizon``, else its ``TimeLimit``), and the world's model
  is the finite-horizon one (``world.finite_horizon``): seals' episodes last exactly ``H`` steps
  and its tables have no terminal states, so at imitation's default discount 1 only the
  ``H``-step model has finite values.

seals is an optional extra (``pip install -e ".[seals]"``; it needs gymnasium, not torch). Any
object with seals' ``TabularModelPOMDP`` attributes works without it.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
import torch

from ..interop import mdp_from_tabular_model
from .tabular import TabularWorld

__all__ = ["SEALS_HINT", "seals_world", "tabular_seals_ids", "make_seals"]

SEALS_HINT = 'env=seals needs seals, which is not installed: pip install -e ".[seals]"'


def make_seals(env_id: str, **make_kwargs: Any) -> Any:
    """``gymnasium.make(env_id)`` with seals' environments registered.

    Raises:
        ImportError: seals (or gymnasium) is not installed, with :data:`SEALS_HINT`.
    """
    try:
        import gymnasium
        import seals  # noqa: F401  (registers the seals/... ids)
    except ImportError:
        raise ImportError(SEALS_HINT) from None
    with warnings.catch_warnings():
        # seals declares float64 Box bounds that gymnasium casts to float32 and warns about, once per
        # environment: nothing a user of the tables can act on.
        warnings.filterwarnings("ignore", message=".*precision lowered", category=UserWarning)
        return gymnasium.make(env_id, **make_kwargs)


def tabular_seals_ids() -> list[str]:
    """The registered ``seals/...`` ids whose environment has tables (a ``transition_matrix``), seals installed."""
    import gymnasium

    make_seals("seals/Random-v0")  # registers them
    out = []
    for env_id in [k for k in gymnasium.registry if k.startswith("seals/")]:
        try:
            env = make_seals(env_id)
        except Exception:  # an environment that needs another extra (MuJoCo, Atari) has no tables anyway
            continue
        if hasattr(env.unwrapped, "transition_matrix"):
            out.append(env_id)
    return out


def seals_world(env_or_id: Any, *, features: Any = None, gamma: float = 1.0, horizon: int | None = None,
                tasks: Any = None, dtype: torch.dtype = torch.float64, device: Any = None,
                **make_kwargs: Any) -> TabularWorld:
    """A world from a seals tabular environment, its id, or any object with its tables.

    Args:
        env_or_id: an id for ``gymnasium.make`` (seals installed), an environment, or any object
            with ``transition_matrix (S, A, S)``, ``reward_matrix``, ``initial_state_dist (S,)``
            and ``horizon`` (seals' ``TabularModelPOMDP``; an environment is read past its wrappers).
        features: ``(S, d)``; default the observation matrix, else one-hot states.
        gamma: discount in ``[0, 1]`` (1: imitation's default).
        horizon: steps per episode; default the environment's ``horizon``, else its time limit.
        tasks: start states per task (default: one task per state with ``P0 > 0``).

    Raises:
        ImportError: an id without seals installed (:data:`SEALS_HINT`).
        ValueError: naming the field, for tables that are not an MDP, or no horizon anywhere.
    """
    env = make_seals(env_or_id, **make_kwargs) if isinstance(env_or_id, str) else env_or_id
    if make_kwargs and not isinstance(env_or_id, str):
        raise TypeError(f"gymnasium.make arguments {sorted(make_kwargs)} given with an environment, not an id")
    spec = getattr(env, "spec", None)
    model = getattr(env, "unwrapped", env)
    tm = mdp_from_tabular_model(model, features=features, gamma=gamma, dtype=dtype, device=device)
    H = horizon if horizon is not None else tm.horizon
    if H is None:
        H = getattr(spec, "max_episode_steps", None)
    if H is None:
        raise ValueError(f"horizon: {type(model).__name__} has no horizon and no time limit; expected horizon=H")
    mdp, reward = tm.mdp, tm.reward
    observations = getattr(model, "observation_matrix", None)
    if observations is not None:
        observations = torch.as_tensor(np.asarray(observations, dtype=np.float64))
    true_weights, true_reward = None, reward
    if reward.dim() == 1:
        phi = mdp.features_masked
        w = torch.linalg.lstsq(phi, reward.unsqueeze(-1)).solution.squeeze(-1)
        if torch.allclose(phi @ w, reward, rtol=1e-9, atol=1e-9):
            true_weights, true_reward = w, None
    names = None
    if features is None and observations is None:
        names = [f"state_{s}" for s in range(mdp.num_states)]
    elif features is None and observations is not None and observations.shape[1] == 2:
        names = ["x", "y"]
    return TabularWorld.from_mdp(mdp, true_weights=true_weights, true_reward=true_reward, tasks=tasks, horizon=int(H),
                                 feature_names=names, name=getattr(spec, "id", None) or type(model).__name__,
                                 finite_horizon=int(H), observations=observations)
