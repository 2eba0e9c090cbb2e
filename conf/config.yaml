# torch-aitl: the teaching experiment of the paper (section 6.2). `python train.py teacher=assistive`.
# This file only selects options. Every key, default and allowed value is a dataclass field in
# torch_aitl/config.py (registered in Hydra's ConfigStore; docs/architecture.md lists them):
#   env: car | car_nonlinear | npz | gym      learner: mce_irl      reward: linear | mlp | custom
#   teacher: assistive | agnostic (sets learner.schedule=inv_sqrt) | synthetic | blackbox | curriculum
#            | assistive_rollouts (assistive with teacher.feedback=rollouts; docs/teachers.md)
defaults:
  - base_config        # steps, runs, seed, init_tasks, device, dtype, threads, resume, expert, metrics, logging
  - learner: mce_irl
  - env: car           # after learner: env=npz / env=gym also set learner.radius (torch_aitl/envs/tabular_config.py)
  - teacher: assistive
  - reward: linear
  - _self_
  - experiment: null   # experiment=paper: the paper's figures (a -m sweep); experiment=neural
  # -m sweeps: jobs that differ only in teacher, init_tasks, seed or learner run as ONE batched
  # program (hydra_plugins/torch_aitl_launcher; docs/runs.md); hydra/launcher=basic: one at a time.
  - override hydra/launcher: batched

hydra:
  job:
    chdir: false
  # Run directories never collide: microseconds and the process id (two runs started in the same
  # second get two directories), and a resume writes into the run it continues (torch_aitl.app.rundir).
  run:
    dir: ${aitl_run_dir:${resume},'outputs/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}-${aitl_pid:}'}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}-${aitl_pid:}
  # train.py writes .hydra/ itself once it holds the run directory's lock (Hydra would write it
  # before), and the log file opens only if something is logged.
  output_subdir: null
  job_logging:
    handlers:
      file:
        delay: true
