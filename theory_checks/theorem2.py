"""Theorem 2: the samples needed to estimate R(s) to accuracy eps grow like O(|U|^(n/2)).

Measures samples-to-reach relative error 0.1 against |U| (fixed n) and against n (fixed |U|)
for ALS, RTPM and tabular, fits the growth exponents, and prints them beside the paper's
|U|^(n/2), the tabular |U|^n and the degrees-of-freedom floor D = k (n |U| - n + 1). A
violation is an ALS exponent above the paper's by more than --exponent-tol.

    python theory_checks/theorem2.py            # default sizes
    python theory_checks/theorem2.py --quick    # the CI version
    python theory_checks/theorem2.py --help     # sizes, instances, seed, --json

Same code and flags as ``tesseract-mb check theorem2``; exits 1 on a violation, naming the seed.
"""

import sys

from tesseract_mb.cli import main

if __name__ == "__main__":
    sys.exit(main(["check", "theorem2", *sys.argv[1:]]))
