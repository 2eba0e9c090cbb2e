# aitl-scot [env=car] [starts=all] ...  (torch_aitl/app/scot.py). This file only selects options; every
# key, default and allowed value is a field of torch_aitl/config.py's ScotConfig.
#   experiment=scot_paper: SCOT's paper table (20 random 9 x 9 grids, one-step demonstrations, BIRL).
defaults:
  - scot_config
  - _self_
  - experiment: null
hydra:
  run:
    dir: outputs/scot/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}
  job:
    chdir: false
