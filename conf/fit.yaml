# aitl-fit env=npz env.path=M.npz demos=D.npz  (docs/own-mdp-cli.md)
# Batch MCE-IRL: fit a reward to demonstrations. This file only selects options; every key, default
# and allowed value is a dataclass field (torch_aitl/fit.py: FitAppConfig, FitOptions; the env and
# reward groups of torch_aitl/config.py):
#   env: npz | gym | car | car_nonlinear      reward: linear | mlp | custom
#   demos (mandatory), fit.{state_action, features, optimizer, l2, tol, max_iter, lr},
#   logging.{tensorboard, figures, progress}, device, dtype, threads
defaults:
  - fit_base
  - env: npz
  - reward: linear
  - _self_

hydra:
  run:
    dir: outputs/fit/${now:%Y-%m-%d}/${now:%H-%M-%S}
  job:
    chdir: false
