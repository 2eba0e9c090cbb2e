# Sequential MCE-IRL (Algorithm 2): lambda <- Proj_Omega[lambda - eta_t (mu^{pi_t,s} - mu^xi)].
name: mce_irl
eta: 0.5              # learning rate, or the schedule's scale
schedule: constant    # constant | inv_sqrt (eta / sqrt(t)) | inv_t (eta / t)
radius: 31.6227766    # r, Omega = {||lambda||_2 <= r}; 10 * sqrt(d)
init:                 # batch MCE-IRL pre-training on init_tasks (eq. 1 and 3)
  method: lbfgs       # lbfgs: fit to convergence; gradient: `iters` projected gradient steps of size `lr`
  lr: 0.5
  iters: 300
  demos_per_task: 0   # 0: the expert's exact feature expectations; N > 0: N sampled demos per task
