# aitl-scot [env=car] [starts=all] ...  (torch_aitl/app/scot.py). This file only selects options; every
# key, default and allowed value is a field of torch_aitl/config.py's ScotConfig.
#   experiment=scot_paper: SCOT's paper table (20 random 9 x 9 grids, one-step demonstrations, BIRL).
defaults:
  - scot_config
  - _self_
  - experiment: null
hydra:
  # Never an earlier run's directory (microseconds and the process id); SCOT writes .hydra/ itself
  # once it holds the directory's lock, and the log file opens only if something is logged.
  run:
    dir: outputs/scot/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}-${aitl_pid:}
  sweep:
    dir: multirun/scot/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}-${aitl_pid:}
  output_subdir: null
  job:
    chdir: false
  job_logging:
    handlers:
      file:
        delay: true
