"""Theorem 3: the error bound on model-based policy evaluation.

    sup |Q^pi_{P,R} - Q^pi_{P-hat,R-hat}|
        <= (|1-f| + f|S|eps) gamma / (2 (1-gamma)^2) + eps / (1-gamma)

On estimates produced by the real estimators from sampled transitions, eps the largest
Frobenius error over R-hat(s) and P-hat(s, s'). Tightness = measured sup error / bound.

    python theory_checks/theorem3.py            # default sizes
    python theory_checks/theorem3.py --quick    # the CI version
    python theory_checks/theorem3.py --help     # sizes, instances, seed, --json

Same code and flags as ``tesseract-mb check theorem3``; exits 1 on a violation, naming the seed.
"""

import sys

from tesseract_mb.cli import main

if __name__ == "__main__":
    sys.exit(main(["check", "theorem3", *sys.argv[1:]]))
