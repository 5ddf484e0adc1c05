"""Appendix C.3 (Figure 11): tensor games, Algorithm 1 against a tabular model-based baseline.

The reward of the greedy joint action against environment steps (mean and band over seeds)
at approximation ranks 2 / 8 / 32 on the rank-8 game, and at rank 2 on games of rank 8 / 32 /
128, for n = 5 and 6 agents with |U| = 10.

    python experiments/tensor_games.py --quick             # the CI version
    python experiments/tensor_games.py -o docs/figures      # the full-size figure

Same code and flags as ``tesseract-mb experiment tensor-games`` (``--seed``, ``--seeds``,
``--scheduler ADDRESS``, ``--in-process``, ``--json``).
"""

import sys

from tesseract_mb.cli import main

if __name__ == "__main__":
    sys.exit(main(["experiment", "tensor-games", *sys.argv[1:]]))
