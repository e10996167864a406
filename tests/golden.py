"""Locate and load the golden single-scattering cases (float64 reference radiance ``L`` per ray).

Search order for :func:`golden_path`:

1. the environment variable ``AIRLIGHT_GOLDEN`` (an explicit override; it must exist);
2. the in-repo copy ``tests/data/inscatter_cases.json`` (keeps the repo self-contained and the tests
   deterministic on a clean clone);
3. the shared original ``<repo>/../shared/golden/inscatter_cases.json``.

``tests/test_reference.py`` checks that the in-repo copy equals the shared original whenever the latter
exists, so the copy cannot silently go stale.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

TESTS_DIR = Path(__file__).resolve().parent
REPO_DIR = TESTS_DIR.parent
FILE_NAME = "inscatter_cases.json"
LOCAL_GOLDEN = TESTS_DIR / "data" / FILE_NAME
SHARED_GOLDEN = REPO_DIR.parent / "shared" / "golden" / FILE_NAME


def shared_golden_path() -> Path | None:
    """The shared original, or ``None`` where it does not exist (e.g. an unrelated checkout)."""
    return SHARED_GOLDEN if SHARED_GOLDEN.is_file() else None


def golden_path() -> Path:
    env = os.environ.get("AIRLIGHT_GOLDEN")
    if env:
        p = Path(env).expanduser()
        if not p.is_file():
            raise FileNotFoundError(f"AIRLIGHT_GOLDEN={env!r} is not a file")
        return p
    for p in (LOCAL_GOLDEN, SHARED_GOLDEN):
        if p.is_file():
            return p
    raise FileNotFoundError(
        f"golden cases not found: set AIRLIGHT_GOLDEN, or provide {LOCAL_GOLDEN} or {SHARED_GOLDEN}")


def load_document(path: str | os.PathLike | None = None) -> dict:
    """The whole JSON document (``{'note': ..., 'cases': [...]}``)."""
    with open(path or golden_path(), encoding="utf-8") as f:
        return json.load(f)


def load_cases(path: str | os.PathLike | None = None) -> list[dict]:
    """The list of golden cases: dicts with ``kind, o, d, t_max (None = ∞), sigma_t, sigma_s, g,
    light {pos, intensity[, axis, cutoff, beam (degrees)]}, L``."""
    return load_document(path)["cases"]
