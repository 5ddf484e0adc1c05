"""``python -m tesseract_mb.cli``: the ``tesseract-mb`` command."""

from __future__ import annotations

import sys

from ._main import main

if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
