# Your own reward module, no library change needed:
#   python train.py reward=custom reward.model._target_=my_pkg.rewards.MyReward +reward.model.width=64
# The class is built as _target_(num_features=d, **other model keys) and must map features (S, d)
# to rewards (S,) (torch_aitl.rewards; README, Neural reward features). The rest is as reward=mlp.
name: custom
model:
  _target_: ???
init_seed: 0
optimizer: sgd            # sgd | adam
eta: 0.05
radius: null
fit:
  optimizer: lbfgs
  lr: 1.0
  iters: 200
