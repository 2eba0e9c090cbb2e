"""Entry point: `python train.py teacher=assistive` (see conf/config.yaml, the README and docs/runs.md).

Exit status: 0 finished; 2 a bad config, resume or memory estimate (one line naming the key);
3 the run directory is held by another process; 1 any other failure; 128 + N when signal N
(SIGINT, SIGTERM) interrupted the run after a checkpoint. In a ``-m`` sweep the first job that
does not finish ends the sweep with its status. The last line printed says where the outputs are.
The work is :func:`torch_aitl.launcher.run_jobs`, which the ``batched`` sweep launcher shares.
"""

import time

STARTED = time.perf_counter()  # before the imports: summary.json's wall time includes them

import hydra  # noqa: E402
from hydra.core.hydra_config import HydraConfig  # noqa: E402
from omegaconf import DictConfig  # noqa: E402

from torch_aitl.launcher import JobSpec, run_jobs  # noqa: E402
from torch_aitl.rundir import register_resolvers  # noqa: E402

register_resolvers()  # conf/config.yaml's hydra.run.dir uses them


@hydra.main(version_base="1.3", config_path="conf", config_name="config")
def main(cfg: DictConfig) -> dict:
    hc = HydraConfig.get()
    spec = JobSpec(cfg, hc.runtime.output_dir, hc, list(hc.overrides.task))
    return run_jobs([spec], started=STARTED)[0]


def _exit_now(code) -> None:
    """End the process as ``sys.exit(code)`` would, without the interpreter's teardown.

    Everything a normal exit does for the outputs happens first: other threads are joined, the
    ``atexit`` handlers run (logging's flush and close among them), the standard streams are
    flushed. What is skipped is freeing every module and object one by one, which after
    ``import torch`` takes about half a second and writes nothing.
    """
    import atexit
    import os
    import sys
    import threading

    if code is not None and not isinstance(code, int):  # sys.exit("message"): printed, status 1
        print(code, file=sys.stderr)
        code = 1
    for thread in threading.enumerate():  # what the interpreter would wait for
        if thread is not threading.current_thread() and not thread.daemon:
            thread.join()
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except Exception:  # noqa: BLE001 - a closed pipe: nothing more to write
            pass
    os._exit(code or 0)


if __name__ == "__main__":
    try:
        main()
    except SystemExit as exit_:  # Hydra's errors and run_jobs' statuses (docs/runs.md)
        _exit_now(exit_.code)
    _exit_now(0)
