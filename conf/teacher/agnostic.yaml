# @package _global_
# Algorithm 3: i.i.d. expert demonstrations; eta_t ~ 1/sqrt(t) (Theorem 1), output lambda_avg.
teacher:
  name: agnostic
learner:
  schedule: inv_sqrt
