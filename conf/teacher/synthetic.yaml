# The unconstrained optimum mu^syn of objective (6) (Delta = 0); beta null means 1 / eta_t.
name: synthetic
beta: null
