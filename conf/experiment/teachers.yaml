# @package _global_
# The teachers of the field side by side (docs/teachers.md): `python train.py -m experiment=teachers`.
# One job per teacher, 30 runs x 300 steps each (the defaults); the callback writes teachers/ in the
# sweep dir: table.md (demonstrations to 50/25/10% of the initial ||lambda_t - lambda*|| and value
# gap, final values), teachers.png, report.json, and SCOT's batch-teaching table on the same world.
# assistive_rollouts is `teacher=assistive teacher.feedback=rollouts` (teacher.rollouts=4); sweep
# the rollouts with e.g. `python train.py -m experiment=teachers teacher=assistive_rollouts
# teacher.rollouts=1,4,16,64`.
hydra:
  sweep:
    dir: multirun/teachers/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}-${aitl_pid:}  # a new directory for every sweep
  sweeper:
    params:
      teacher: agnostic,blackbox,curriculum,assistive_rollouts,assistive,synthetic
  callbacks:
    teachers_report:
      _target_: torch_aitl.app.comparison.TeachersReport
