"""Progress bars of the commands (``dataset``, ``fit``, ``animate``, the passes of ``render`` and
``compare``): ``tqdm`` on stderr, with one policy for all of them.

* :func:`bar` returns a ``tqdm`` bar that is drawn only when stderr is a terminal (``disable=None``)
  and never when the caller turned progress off (``-q``); a log file or a pipe gets no bar at all.
* :func:`printer` turns a ``log`` callable (``print`` by default in the tools) into one that writes
  through ``tqdm.write`` so that a line printed while a bar is drawn does not tear it.
"""
from __future__ import annotations

import sys


def bar(total=None, desc: str = "", enabled: bool = True, unit: str = "it", **kw):
    """A ``tqdm`` bar on stderr: ``total`` steps (None: a counter), hidden unless ``enabled`` and
    stderr is a terminal; ``leave=False`` (the commands print their own summary line)."""
    from tqdm import tqdm

    kw.setdefault("leave", False)
    kw.setdefault("dynamic_ncols", True)
    return tqdm(total=total, desc=desc, unit=unit, disable=None if enabled else True, file=sys.stderr, **kw)


def printer(log):
    """``log`` as given, except ``print``, which becomes ``tqdm.write`` (same output, bar-safe)."""
    if log is not print:
        return log
    from tqdm import tqdm

    return lambda *a, **k: tqdm.write(" ".join(str(x) for x in a), file=k.get("file"))
