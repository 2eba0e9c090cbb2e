# @package _global_
# SCOT's paper table (Brown and Niekum, AAAI 2019; docs/teachers.md): `aitl-scot experiment=scot_paper`.
# 20 random 9 x 9 grids (8 one-hot cell types, Laplace weights with ||w||_1 = 1, gamma 0.95), candidates:
# one one-step expert demonstration from every state; the SCOT set and 5 random sets of its size fitted by
# Bayesian IRL (alpha 100, hard Q) on their distinct (s, a) pairs; table.md: each world and the means.
defaults:
  - override /env: random_grid
starts: all
horizon: 1
learner: birl
random_sets: 5
worlds: 20
