"""The application layer: everything that uses Hydra, OmegaConf, TensorBoard, tqdm or matplotlib.

The library (``torch_aitl`` outside this package) computes; this package runs it from the command
line and records it: the run loop with its checkpoints and resume, the logs, the figures, the
reports and the sweep launcher (docs/architecture.md).
"""

import time

#: ``time.perf_counter()`` when the application was imported: where a run's ``wall_seconds`` starts.
STARTED = time.perf_counter()
