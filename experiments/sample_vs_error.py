"""Relative Frobenius error of R-hat and P-hat against the number of samples.

Tabular, RTPM, ALS and ALS + median-of-means on the same instances and data, log-log, median
and min-max band over instances, with the parametric floor sqrt(sigma^2 D / N).

    python experiments/sample_vs_error.py --quick             # the CI version
    python experiments/sample_vs_error.py -o docs/figures      # the full-size figure

Same code and flags as ``tesseract-mb experiment sample-vs-error`` (``--seed``, ``--seeds``,
``--scheduler ADDRESS``, ``--in-process``, ``--json``).
"""

import sys

from tesseract_mb.cli import main

if __name__ == "__main__":
    sys.exit(main(["experiment", "sample-vs-error", *sys.argv[1:]]))
