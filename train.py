"""``python train.py teacher=assistive``: the teaching experiment (the installed command is ``aitl-train``).

Everything is :mod:`torch_aitl.app.train` (docs/runs.md lists the options, outputs and exit statuses).
"""

from torch_aitl.app.train import main

if __name__ == "__main__":
    main()
