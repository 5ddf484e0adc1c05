"""Measured policy-evaluation error against Theorem 3's bound.

The instances of `tesseract-mb check theorem3`, as a scatter with the line y = x and a
histogram of the tightness.

    python experiments/theorem3.py --quick             # the CI version
    python experiments/theorem3.py -o docs/figures      # the full-size figure

Same code and flags as ``tesseract-mb experiment theorem3`` (``--seed``, ``--seeds``,
``--scheduler ADDRESS``, ``--in-process``, ``--json``).
"""

import sys

from tesseract_mb.cli import main

if __name__ == "__main__":
    sys.exit(main(["experiment", "theorem3", *sys.argv[1:]]))
