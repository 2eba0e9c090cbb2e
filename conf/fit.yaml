# aitl-fit env=npz env.path=M.npz demos=D.npz  (docs/own-mdp-cli.md, docs/coming-from-imitation.md)
# Batch MCE-IRL: fit a reward to demonstrations. This file only selects options; every key, default
# and allowed value is a dataclass field (torch_aitl/fit.py: FitAppConfig, FitOptions; the env and
# reward groups of torch_aitl/config.py):
#   env: npz | gym | seals | car | car_nonlinear      reward: linear | mlp | custom
#   demos (mandatory), demos_format (auto | aitl | imitation | episodes),
#   fit.{state_action, features, optimizer, l2, tol, max_iter, lr, horizon, strict},
#   logging.{tensorboard, figures, progress}, device, dtype, threads
defaults:
  - fit_base
  - env: npz
  - reward: linear
  - _self_

hydra:
  run:
    # Never an earlier fit's directory: microseconds and the process id; the fit writes .hydra/
    # itself once it holds the directory's lock.
    dir: outputs/fit/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}-${aitl_pid:}
  output_subdir: null
  job:
    chdir: false
  job_logging:  # the log file opens only if something is logged
    handlers:
      file:
        delay: true
