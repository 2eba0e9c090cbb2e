"""Entry point: `python train.py teacher=assistive` (see conf/config.yaml, the README and docs/runs.md).

Exit status: 0 finished; 2 a bad config, resume or memory estimate (one line naming the key);
3 the run directory is held by another process; 1 any other failure; 128 + N when signal N
(SIGINT, SIGTERM) interrupted the run after a checkpoint. In a ``-m`` sweep the first job that
does not finish ends the sweep with its status. The last line printed says where the outputs are.
The work is :func:`torch_aitl.launcher.run_jobs`, which the ``batched`` sweep launcher shares.
"""

import time

STARTED = time.perf_counter()  # before the imports: summary.json's wall time includes them

import os  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402

# Not a run (Hydra prints something and exits), or no figures asked for on the command line.
_NO_RUN = {"-h", "--help", "--hydra-help", "-c", "--cfg", "-i", "--info", "-sc", "--shell-completion", "-p", "--package"}
_FIGURES_OFF = {"false", "0", "no", "off"}


def _start_figure_process() -> "subprocess.Popen | None":
    """Start the run's figure process now, before torch is imported (1.5-2 s on one core, while the
    other is idle): ``torch_aitl.runner.FigureWorker``'s command, which the run then adopts, so
    that matplotlib is imported and warmed up long before the figures are due. Not started for
    ``logging.figures=false`` on the command line or a command that runs nothing; a run whose
    config turns figures off lets it go (it exits at the end of its input)."""
    args = [a.lower() for a in sys.argv[1:]]
    if any(a in _NO_RUN for a in args) or any(a.lstrip("+~").startswith("logging.figures=")
                                               and a.split("=", 1)[1] in _FIGURES_OFF for a in args):
        return None
    env = {**os.environ, **{k: "1" for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}}
    try:
        return subprocess.Popen(_figure_command(), stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                stderr=subprocess.DEVNULL, start_new_session=True, env=env)
    except OSError:
        return None


def _figure_command() -> list[str]:
    """``FigureWorker.command()`` of this tree's torch_aitl, without importing it (it imports torch);
    tests/test_train.py checks that the two agree."""
    plots = os.path.join(os.path.dirname(os.path.abspath(__file__)), "torch_aitl", "plots.py")
    code = ("import sys; sys.path[:] = [p for p in sys.path if p not in ('', '.')]; import runpy; "
            f"runpy.run_path({plots!r})['serve'](); import os; os._exit(0)")
    return [sys.executable, "-c", code]


class _Started:
    """The figure process started above, taken once (the first run takes it; later runs start
    their own). It pickles empty: a launcher that ships the task function to other processes
    (joblib's) ships no process with it."""

    def __init__(self, proc: "subprocess.Popen | None" = None) -> None:
        self.proc = proc

    def take(self) -> "subprocess.Popen | None":
        proc, self.proc = self.proc, None
        return proc

    def __reduce__(self):
        return _Started, ()


_FIGURE_PROCESS = _Started(_start_figure_process() if __name__ == "__main__" else None)
take_figure_process = _FIGURE_PROCESS.take  # torch_aitl.launcher.launch finds it in main's globals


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
    return run_jobs([spec], started=STARTED, figure_process=take_figure_process())[0]


def _exit_now(code) -> None:
    """End the process as ``sys.exit(code)`` would, without the interpreter's teardown.

    Everything a normal exit does for the outputs happens first, in the interpreter's order:
    ``threading``'s shutdown (its exit callbacks, e.g. those that stop a process pool's manager
    thread, then the join of every other non-daemon thread), the ``atexit`` handlers (logging's
    flush and close among them), the standard streams flushed. What is skipped is freeing every
    module and object one by one, which after ``import torch`` takes about half a second and
    writes nothing. Where ``threading`` has no ``_shutdown`` (not CPython), it exits normally.
    """
    import atexit
    import threading

    shutdown = getattr(threading, "_shutdown", None)
    if shutdown is None:
        sys.exit(code)
    if code is not None and not isinstance(code, int):  # sys.exit("message"): printed, status 1
        print(code, file=sys.stderr)
        code = 1
    shutdown()  # what Py_FinalizeEx does first
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except Exception:  # noqa: BLE001 - a closed pipe: nothing more to write
            pass
    os._exit(code or 0)


if __name__ == "__main__":
    from torch_aitl.composes import share_mode_compose

    share_mode_compose(multirun=any(a == "-m" or a.startswith("--mu") for a in sys.argv[1:]))  # one compose, not two
    try:
        main()
    except SystemExit as exit_:  # Hydra's errors and run_jobs' statuses (docs/runs.md)
        _exit_now(exit_.code)
    _exit_now(0)
