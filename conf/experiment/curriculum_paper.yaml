# @package _global_
# The curriculum paper's car-driving experiment (Yengera et al., NeurIPS 2021; docs/teachers.md):
#   python train.py -m experiment=curriculum_paper
# One job per teacher and layout: CUR, Cur-L, Agn (agnostic) and Omn (the omniscient assistive
# teacher), on the car world with the carpool task T7 (env=car_nonlinear), the authors' quadratic
# reward learner a . phi + (b . phi)^2 from a = b = 1, unprojected (reward=quadratic, reward.radius
# null), pre-trained on T0-T3, then 200 demonstrations at the constant step 0.17 for every teacher
# (Agn included: learner.schedule=constant), 10 expert rollouts per start state, the hard-optimal
# expert inside CUR's ratio. The callback writes curriculum_paper/ in the sweep dir: table.md (value
# gap at t = 200 per teacher and layout, mean +- standard error over runs, and over layouts) and
# curriculum_paper.png (value gap against t). Cut to 5 runs and layouts 0-3 to run in minutes on a
# 2-core CPU; more with e.g. `runs=10 env.layout_seed=0,1,2,3,4,5`.
defaults:
  - override /env: car_nonlinear
  - override /reward: quadratic
steps: 200
runs: 5
reward:
  eta: 0.17
  radius: null
learner:
  schedule: constant
hydra:
  sweep:
    dir: multirun/curriculum_paper/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}-${aitl_pid:}  # a new directory for every sweep
  sweeper:
    params:
      # curriculum_paper: CUR (teacher=curriculum teacher.demos_per_start=10 teacher.expert=optimal);
      # curriculum_learner_paper: Cur-L (the same, teacher.variant=learner); assistive_paper: Omn
      # (teacher=assistive teacher.demos_per_start=10)
      teacher: curriculum_paper,curriculum_learner_paper,agnostic,assistive_paper
      env.layout_seed: 0,1,2,3
  callbacks:
    curriculum_paper_report:
      _target_: torch_aitl.app.comparison.CurriculumPaperReport
