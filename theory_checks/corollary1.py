"""Corollary 1.1: Q_{t+1} = Pi_k T^pi Q_t converges to Q^pi for k >= k1 + k2 |S|.

From a random Q_0, the sup-norm error over (s, u) must stay below gamma^t times the initial
error at every step t >= 1. Tightness = the largest error / (gamma^t error_0).

    python theory_checks/corollary1.py            # default sizes
    python theory_checks/corollary1.py --quick    # the CI version
    python theory_checks/corollary1.py --help     # sizes, instances, seed, --json

Same code and flags as ``tesseract-mb check corollary1``; exits 1 on a violation, naming the seed.
"""

import sys

from tesseract_mb.cli import main

if __name__ == "__main__":
    sys.exit(main(["check", "corollary1", *sys.argv[1:]]))
