# aitl-scot [env=car] [starts=all] ...  (torch_aitl/app/scot.py). This file only selects options; every
# key, default and allowed value is a field of torch_aitl/config.py's ScotConfig.
#   experiment=scot_paper: SCOT's paper table (20 random 9 x 9 grids, one-step demonstrations, BIRL).
defaults:
  - scot_config
  - _self_
  - experiment: null
hydra:
  callbacks:  # a -m sweep refused for a bad job option leaves no directory behind
    sweep_started:
      _target_: torch_aitl.app.cli.SweepStarted
  # --help: the header, the groups, every key with its value and what it means, the footer
  # (the template is made by torch_aitl/app/cli.py).
  help:
    app_name: aitl-scot
    header: |-
      aitl-scot: SCOT's minimal teaching set (Brown and Niekum 2019) on any world, against random sets.
      Usage: aitl-scot [env=...] [key=value ...]      the paper's table: aitl-scot experiment=scot_paper
    footer: |-
      Exit status: 0 done; 2 a bad option (one line); 3 the directory is in use.
      --cfg job prints the composed config; --hydra-help Hydra's flags.
    template: ${aitl_help:scot}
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
