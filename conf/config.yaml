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
  callbacks:  # a -m sweep refused for a bad job option leaves no directory behind
    sweep_started:
      _target_: torch_aitl.app.cli.SweepStarted
  # --help: the header, the groups, every key with its value and what it means, the footer
  # (the template is made by torch_aitl/app/cli.py).
  help:
    app_name: aitl-train
    header: |-
      aitl-train (python train.py in a clone): teach sequential MCE-IRL learners (docs/runs.md).
      Usage: aitl-train [group=option ...] [key=value ...]      sweeps: aitl-train -m teacher=assistive,agnostic
      Writes metrics.csv, summary.json, TensorBoard, figures and checkpoints; resume=<dir> continues a run.
    footer: |-
      Exit status: 0 finished; 2 a bad option, file or directory (one line); 3 the run directory is in use;
      128 + N interrupted by signal N after a checkpoint. --cfg job prints the composed config; --hydra-help Hydra's flags.
    template: ${aitl_help:train}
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
