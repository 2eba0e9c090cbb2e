# The Hydra configs, shipped in the wheel as the package ``torch_aitl.conf`` (pyproject.toml maps
# it to this folder) and found by the entry points as ``pkg://torch_aitl.conf``.
