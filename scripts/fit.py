#!/usr/bin/env python3
"""``airlight fit`` as a script: ``python scripts/fit.py TARGET.exr SCENE --params sigma_t,albedo,g
[--iters N] [-o DIR] [--force]`` (see ``mitsuba_airlight/fit.py`` for the method and outputs)."""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from mitsuba_airlight.fit import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
