# The car-driving world (paper section 6.1; NOTES.md). Lane contents: torch_aitl/envs/car_world.py
# DEFAULT_LANES, or give `lanes:` as a list of {name, columns: [a_type, b_type], objects: [...]}.
name: car
layout_seed: 0        # the seeded draw of cars, stones and pedestrians
rows: 10
gamma: 0.99
slip: 0.0             # probability an action is replaced by a uniform one (0: deterministic, as the paper)
normalize_weights: true
weights: null         # null: Table 1
lanes: null           # null: the defaults of NOTES.md
lanes_per_task: 1     # lanes drawn per task: 161 states at 1, ~10^6 at 6250 (README, Performance and scale)
sparse: true          # transitions as sparse successors (false: the dense (S, A, S) tensor)
