#!/usr/bin/env python3
"""Thin wrapper: ``python scripts/compare.py SCENE [options]`` == ``airlight compare SCENE [options]``
(see ``airlight compare --help``; the work is done by :func:`mitsuba_airlight.render.compare`)."""
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from mitsuba_airlight.cli import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main(["compare", *sys.argv[1:]]))
