"""||Q_t - Q^pi|| against t for several ranks k, below and above k1 + k2 |S|.

Q <- Pi_k T^pi Q on independent-transition MMDPs, median and band over instances, and the
error relative to Q_0 beside gamma^t.

    python experiments/planner.py --quick             # the CI version
    python experiments/planner.py -o docs/figures      # the full-size figure

Same code and flags as ``tesseract-mb experiment planner`` (``--seed``, ``--seeds``,
``--scheduler ADDRESS``, ``--in-process``, ``--json``).
"""

import sys

from tesseract_mb.cli import main

if __name__ == "__main__":
    sys.exit(main(["experiment", "planner", *sys.argv[1:]]))
