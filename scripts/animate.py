#!/usr/bin/env python3
"""Thin wrapper: ``python scripts/animate.py SCENE --frames N [options]`` == ``airlight animate SCENE ...``
(the lighthouse beam turning: per-frame time, kernels compiled and memory; see
:mod:`mitsuba_airlight.animate`)."""
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from mitsuba_airlight.animate import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
