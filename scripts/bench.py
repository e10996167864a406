#!/usr/bin/env python3
"""Thin wrapper: ``python scripts/bench.py [options]`` == ``airlight bench [options]``
(see ``--help``; the work is done by :mod:`mitsuba_airlight.bench`)."""
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from mitsuba_airlight.bench import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
