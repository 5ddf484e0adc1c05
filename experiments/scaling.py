"""Samples to reach relative error 0.1 against |U| (fixed n) and n (fixed |U|).

ALS, RTPM and tabular, with fitted exponents and the reference curves |U|^(n/2), |U|^n and D.

    python experiments/scaling.py --quick             # the CI version
    python experiments/scaling.py -o docs/figures      # the full-size figure

Same code and flags as ``tesseract-mb experiment scaling`` (``--seed``, ``--seeds``,
``--scheduler ADDRESS``, ``--in-process``, ``--json``).
"""

import sys

from tesseract_mb.cli import main

if __name__ == "__main__":
    sys.exit(main(["experiment", "scaling", *sys.argv[1:]]))
