"""Benchmark 4's other side: time HumanCompatibleAI imitation's ``mce_partition_fh`` and
``mce_occupancy_measures`` on MDPs written by :mod:`benchmarks.run`.

Runs in whichever interpreter has ``imitation`` installed (a separate virtual environment:
``benchmarks/setup_imitation.sh``), so it imports nothing from torch_aitl::

    python benchmarks/imitation_worker.py IN.npz OUT.npz

``IN.npz``: ``transitions (S, A, S)``, ``reward (S,)``, ``initial (S,)``, ``gamma``, ``horizon``,
``repeats``. ``OUT.npz``: ``V (H, S)``, ``pi (H, S, A)``, ``D (H + 1, S)``, ``Dcum (S,)`` and
``seconds (repeats,)``, the wall time of each planning + occupancy call.
"""

import sys
import time
import types

import numpy as np


def main(argv) -> int:
    src, dst = argv
    from imitation.algorithms import mce_irl  # noqa: E402  (only in the imitation environment)

    import imitation

    f = np.load(src)
    T = np.ascontiguousarray(f["transitions"])
    S, A, _ = T.shape
    # imitation reads only these attributes of its TabularModelPOMDP.
    env = types.SimpleNamespace(
        horizon=int(f["horizon"]), state_dim=S, action_dim=A, transition_matrix=T,
        reward_matrix=f["reward"], initial_state_dist=f["initial"],
    )
    gamma, reward = float(f["gamma"]), f["reward"]
    seconds = []
    for _ in range(int(f["repeats"])):
        t0 = time.perf_counter()
        V, _, pi = mce_irl.mce_partition_fh(env, reward=reward, discount=gamma)
        D, Dcum = mce_irl.mce_occupancy_measures(env, reward=reward, pi=pi, discount=gamma)
        seconds.append(time.perf_counter() - t0)
    try:
        import threadpoolctl

        blas = "; ".join(f"{i['internal_api']} {i['version']} ({i.get('architecture', '?')}), {i['num_threads']} threads"
                         for i in threadpoolctl.threadpool_info() if i["user_api"] == "blas")
    except ImportError:
        blas = "unknown BLAS"
    np.savez(dst, V=V, pi=pi, D=D, Dcum=Dcum, seconds=np.array(seconds), version=imitation.__version__,
             numpy=np.__version__, blas=blas)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
