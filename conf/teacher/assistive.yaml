# Algorithm 4: argmin of objective (6) over a pool, scored in one batched tensor evaluation.
name: assistive
demos_per_start: 5        # N sampled expert demonstrations per start state (per run)
include_expected: true    # also offer the exact expert feature expectations mu^{pi^E, s}
