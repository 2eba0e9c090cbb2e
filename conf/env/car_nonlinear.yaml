# The car world with a true reward that is not linear in the 10 features (torch_aitl/envs/variants.py):
# R(s) = (<w, phi(s)> + sum_j c_j prod_{f in F_j} phi_f(s)) / (||w||_1 + sum_j |c_j|).
# Default "carpool": T7 is an HOV lane with cars in both columns; HOV is the fast lane (+3) but
# driving up behind a car in it costs c = -5 more than the usual car1 = -2. Lanes T0-T6 are the paper's.
name: car_nonlinear
layout_seed: 0        # T0-T6 draw exactly as env=car with the same seed
rows: 10
gamma: 0.99
slip: 0.0
normalize_weights: true
weights: [1.0, -1.0, -0.5, -5.0, -10.0, 3.0, -2.0, -5.0, 0.0, 0.0]   # road stone grass car ped HOV car1 ped1 nocar1 noped1
interactions:
  - features: [HOV, car1]
    weight: -5.0
lanes: null           # null: the paper's T0-T6 and the carpool T7 (variants.CARPOOL_LANES)
