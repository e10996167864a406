"""A plain ``pip install`` (no test or cluster extra) runs every shipped command.

Each command is run in a subprocess whose import system refuses the test and cluster extras' packages
(read from ``pyproject.toml``), so a module of the package that imports one of them (at import time or
lazily, inside a command) fails here with ImportError; ``dataset`` runs in-process without Ray, and
``dataset --ray`` says in one line what to install.
"""
from __future__ import annotations

import subprocess
import sys
import textwrap
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
TEST_EXTRA = sorted({r.split("[")[0].split(">")[0].split("=")[0].split("<")[0].strip().lower()
                     for extra in ("test", "cluster")
                     for r in PYPROJECT["project"]["optional-dependencies"][extra]})

RUNNER = textwrap.dedent("""
    import importlib, importlib.abc, pkgutil, sys
    BLOCKED = set(sys.argv[1].split(","))

    class Refuse(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in BLOCKED:
                raise ImportError(f"{name} is in the test extra, not in a plain install")
            return None

    for m in [m for m in sys.modules if m.split(".")[0] in BLOCKED]:
        del sys.modules[m]
    sys.meta_path.insert(0, Refuse())
    if sys.argv[2] == "--import-all":
        import mitsuba as mi
        mi.set_variant("llvm_ad_rgb")
        import mitsuba_airlight
        names = [m.name for m in pkgutil.walk_packages(mitsuba_airlight.__path__, "mitsuba_airlight.")
                 if not m.name.endswith("__main__")]  # runs the CLI
        for n in names:
            importlib.import_module(n)
        print("imported", len(names))
        sys.exit(0)
    from mitsuba_airlight.tools.cli import main
    sys.exit(main(sys.argv[2:]))
""")


def run_plain(*argv, cwd=ROOT, timeout=600):
    return subprocess.run([sys.executable, "-c", RUNNER, ",".join(TEST_EXTRA), *map(str, argv)],
                          capture_output=True, text=True, timeout=timeout, cwd=cwd)


def test_the_blocker_blocks():
    assert TEST_EXTRA and "pytest" in TEST_EXTRA and "ray" in TEST_EXTRA
    p = subprocess.run([sys.executable, "-c", RUNNER.replace("from mitsuba_airlight.tools.cli import main",
                                                             "import " + TEST_EXTRA[0]),
                        ",".join(TEST_EXTRA), "x"], capture_output=True, text=True, timeout=60)
    assert p.returncode != 0 and "not in a plain install" in p.stderr


def test_every_module_imports_without_the_test_extra():
    p = run_plain("--import-all")
    assert p.returncode == 0, p.stderr[-2000:]
    assert "imported" in p.stdout


@pytest.mark.parametrize("argv", [
    ["info"],
    ["render", "scenes/point_fog.xml", "--res", "8x8", "--spp", "1", "-q", "-o", "{tmp}/p.exr"],
    ["bench", "--scenes", "point_fog", "--res", "8", "--degrees", "2", "--max-spp", "1", "--max-steps", "4",
     "--ref-steps", "16", "--repeats", "1", "--check-rays", "3", "--no-targets", "--out", "{tmp}/bench"],
    ["animate", "scenes/spot_floor.xml", "--frames", "2", "--res", "8x8", "--spp", "1", "-o", "{tmp}/frames"],
    ["dataset", "scenes/point_fog.xml", "--count", "2", "--vary", "sigma_t=0.1:0.3", "--res", "8x8", "--spp", "1",
     "-o", "{tmp}/data"],
], ids=["info", "render", "bench", "animate", "dataset"])
def test_shipped_commands_run_without_the_test_extra(tmp_path, argv):
    p = run_plain(*[a.replace("{tmp}", str(tmp_path)) for a in argv])
    assert p.returncode == 0, (p.stdout[-1000:], p.stderr[-2000:])
    assert "Traceback" not in p.stderr and "ImportError" not in p.stderr, p.stderr[-2000:]


def test_dataset_ray_without_the_cluster_extra_says_what_to_install(tmp_path):
    p = run_plain("dataset", "scenes/point_fog.xml", "--count", "2", "--vary", "sigma_t=0.1:0.3", "--res", "8x8",
                  "--spp", "1", "-o", tmp_path / "data", "--ray")
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr[-2000:]
    assert "airlight: error: --ray needs Ray" in p.stderr and "mitsuba-airlight[cluster]" in p.stderr, p.stderr
    assert not (tmp_path / "data").exists()
