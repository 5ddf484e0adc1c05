"""Shared pytest configuration: hypothesis profiles.

Profiles (select one with ``--hypothesis-profile=NAME``; without the option hypothesis uses
its "default" profile, 100 examples, and nothing here is loaded):

- ``slow``: 2000 examples per property test and no deadline, for a longer search, e.g.
  ``OPENBLAS_NUM_THREADS=1 python -m pytest tests/test_theory.py --hypothesis-profile=slow``.

Test modules whose property tests set ``max_examples`` explicitly keep their own count under
every profile; ``tests/test_theory.py`` takes the profile's count with a floor of 200, on a
fixed (derandomized) set of examples unless the profile asks for more than 200, when it
searches at random.
"""

from __future__ import annotations

from hypothesis import settings

settings.register_profile("slow", max_examples=2000, deadline=None)
