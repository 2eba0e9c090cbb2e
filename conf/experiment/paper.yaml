# @package _global_
# Reproduce Figure 2 (assistive vs agnostic, initial skills T0-T3) and Figure 3 (curriculum for
# initial skills T0, T0-T3, T0-T5): `python train.py -m experiment=paper`.
# The sweep runs every (teacher, init_tasks) pair at the defaults (300 steps, 30 runs); the
# callback writes paper/ in the sweep dir.
hydra:
  sweep:
    dir: multirun/paper/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}-${aitl_pid:}  # a new directory for every sweep
  sweeper:
    params:
      teacher: assistive,agnostic
      init_tasks: "[0],[0,1,2,3],[0,1,2,3,4,5]"
  callbacks:
    paper_report:
      _target_: torch_aitl.app.report.PaperReport
