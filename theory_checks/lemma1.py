"""Lemma 1: TV(f P-hat(.|s,u), P(.|s,u)) <= (|1 - f| + f |S| eps) / 2.

On estimates of P produced by the real estimators (ALS, RTPM, tabular) from sampled
transitions, at every (s, u) and for the policy-averaged chains, with f inside Lemma 1's
interval. Tightness = TV / bound at the worst (s, u).

    python theory_checks/lemma1.py            # default sizes
    python theory_checks/lemma1.py --quick    # the CI version
    python theory_checks/lemma1.py --help     # sizes, instances, seed, --json

Same code and flags as ``tesseract-mb check lemma1``; exits 1 on a violation, naming the seed.
"""

import sys

from tesseract_mb.cli import main

if __name__ == "__main__":
    sys.exit(main(["check", "lemma1", *sys.argv[1:]]))
