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
  # --help: the header, the groups, every key with its value and what it means, the footer
  # (the template is made by torch_aitl/app/cli.py).
  help:
    app_name: aitl-fit
    header: |-
      aitl-fit: fit a reward to demonstrations by batch MCE-IRL (docs/own-mdp-cli.md).
      Usage: aitl-fit env=npz env.path=M.npz demos=D.npz [key=value ...]
      Writes metrics.csv (the fit's curve), summary.json (the learned weights and the fit's result) and
      TensorBoard into a new directory; fit.png on grid worlds.
    footer: |-
      Exit status: 0 fitted; 1 not converged with fit.strict=true; 2 a bad option or file (one line) or a
      diverged fit; 3 the directory is in use. --cfg job prints the composed config; --hydra-help Hydra's flags.
    template: ${aitl_help:fit}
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
