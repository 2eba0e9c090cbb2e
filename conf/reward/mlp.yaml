# A reward network R_theta(phi(s)) learned by sequential MCE-IRL (torch_aitl.neural; README, Neural reward features):
# theta <- theta - eta_t J^T (rho^{pi_t, s_0} - rho^xi). learner.schedule still applies; learner.eta,
# learner.radius and learner.init.{method, lr, iters} are the linear learner's and are not used.
name: mlp
model:                    # any nn.Module mapping features (S, d) to rewards (S,); called with num_features=d
  _target_: torch_aitl.rewards.MLPReward
  hidden: [32, 32]
  activation: tanh
  zero_output: true       # initial reward 0 everywhere: the uniform policy, as the linear learner's lambda = 0
init_seed: 0              # seeds the initial weights theta_0 (shared by all runs)
optimizer: sgd            # sgd: Algorithm 2's step, the one the assistive teacher's objective (6) models | adam
eta: 0.05                 # learning rate (the scale of learner.schedule)
radius: null              # project theta onto ||theta||_2 <= radius after each step; null: no projection
fit:                      # batch MCE-IRL: pre-training on init_tasks (from theta_0) and theta* (from theta_1)
  optimizer: lbfgs        # lbfgs (to convergence) | adam | sgd (iters full-batch steps of size lr)
  lr: 1.0
  iters: 200
