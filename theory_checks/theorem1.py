"""Theorem 1: rank(Q^pi(s)) <= k1 + k2 |S| for every state and policy.

Both sides on every instance: the explicit CP certificate of Q^pi(s) (equal to a dense Q^pi to
1e-10, at most k1 + rank(P(s)) components) and lower bounds from the matrix ranks of every
unfolding of the dense Q^pi(s), which must not exceed the bound. Tightness = largest unfolding
rank / (k1 + k2 |S|).

    python theory_checks/theorem1.py            # default sizes
    python theory_checks/theorem1.py --quick    # the CI version
    python theory_checks/theorem1.py --help     # sizes, instances, seed, --json

Same code and flags as ``tesseract-mb check theorem1``; exits 1 on a violation, naming the seed.
"""

import sys

from tesseract_mb.cli import main

if __name__ == "__main__":
    sys.exit(main(["check", "theorem1", *sys.argv[1:]]))
