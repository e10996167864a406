#!/usr/bin/env python3
"""Thin wrapper: ``python scripts/render.py SCENE [options]`` == ``airlight render SCENE [options]``
(see ``airlight render --help``; the work is done by :func:`mitsuba_airlight.render.render_to_file`)."""
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from mitsuba_airlight.cli import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main(["render", *sys.argv[1:]]))
