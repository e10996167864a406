"""``airlight dataset``: seeded draws, in-process vs a local Ray cluster, resume, retries, bad ``--vary``.

Tiny renders (point_fog at 16x16, 2 spp). The Ray cluster is started once for the module (127.0.0.1
only, 2 CPUs) and shut down at its end; ``make_dataset``/``--ray`` reuse it instead of starting
their own.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from mitsuba_airlight.tools import dataset, io
from mitsuba_airlight.tools.cli import main
from mitsuba_airlight.tools.render import ensure_variant

ensure_variant("llvm_ad_rgb")

ROOT = Path(__file__).resolve().parent.parent
POINT = ROOT / "scenes" / "point_fog.xml"
VARY = "sigma_t=0.1:0.4:log,albedo=0.5:0.9,intensity=10:80,position=-1/-0.5/-1:1/0.5/0"
TINY = ["--res", "16x16", "--spp", "2", "-q"]


def cli(capsys, *argv):
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def run(capsys, out_dir, count=6, *extra):
    rc, out, err = cli(capsys, "dataset", POINT, "--count", count, "--vary", VARY, *TINY, "-o", out_dir, *extra)
    assert rc == 0, err
    return out


def manifest(out_dir) -> list[dict]:
    return [json.loads(line) for line in (Path(out_dir) / dataset.MANIFEST).read_text().splitlines()]


def settled(records):
    """The records without what differs between runs (render time, worker, kernels)."""
    return [{k: v for k, v in r.items() if k != "run"} for r in records]


def images(out_dir, n):
    return [io.read_exr(Path(out_dir) / dataset.image_file(i))[0] for i in range(n)]


def compiled_after_first(records) -> int:
    seen, later = set(), 0
    for r in records:
        w = r["run"]["worker"]
        if w in seen:
            later += r["run"]["kernels_compiled"]
        seen.add(w)
    return later


@pytest.fixture(scope="module")
def ray_cluster():
    import ray

    ray.init(num_cpus=2, include_dashboard=False, _node_ip_address="127.0.0.1", logging_level="WARNING",
             log_to_driver=False)
    try:
        yield ray
    finally:
        ray.shutdown()


def test_draws_depend_on_seed_and_index_only():
    varies = dataset.parse_vary([VARY])
    a = [dataset.draw(varies, 7, i) for i in range(5)]
    b = [dataset.draw(varies, 7, i) for i in reversed(range(5))][::-1]
    assert a == b and len({json.dumps(x) for x in a}) == 5
    assert dataset.draw(varies, 8, 0) != a[0]
    vals, _ = a[0]
    assert 0.1 <= vals["sigma_t"] <= 0.4 and 0.5 <= vals["albedo"] <= 0.9 and len(vals["position"]) == 3


def test_in_process_and_ray_give_the_same_dataset(tmp_path, capsys, ray_cluster):
    """Same manifest lines (but the run fields) and the same pixels; kernels compile on each
    worker's first image only."""
    run(capsys, tmp_path / "local")
    run(capsys, tmp_path / "ray", 6, "--ray", "--chunk", "2")
    a, b = manifest(tmp_path / "local"), manifest(tmp_path / "ray")
    assert [r["index"] for r in a] == list(range(6))
    assert settled(a) == settled(b)
    assert {r["run"]["worker"] for r in a} != {r["run"]["worker"] for r in b}  # really another process
    for x, y in zip(images(tmp_path / "local", 6), images(tmp_path / "ray", 6)):
        assert x.shape == (16, 16, 3) and x.max() > 0
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-7)
    assert compiled_after_first(a) == 0 and compiled_after_first(b) == 0
    _, hdr = io.read_exr(tmp_path / "ray" / dataset.image_file(3))
    assert json.loads(hdr["dataset_params"]) == a[3]["params"] and hdr["seed"] == str(a[3]["seed"])


@pytest.mark.parametrize("how", ["raise", "exit"])
def test_a_chunk_that_fails_once_is_retried(tmp_path, ray_cluster, how):
    """A task that raises, or whose worker process dies, is run again: nothing is lost."""
    marker = tmp_path / "failed-once"
    res = dataset.make_dataset(POINT, 6, [VARY], tmp_path / "d", res="16x16", spp=2, ray="local", chunk=2,
                               progress=False, log=None,
                               fail_once=str(marker) if how == "raise" else f"exit:{marker}")
    assert marker.exists()  # the failure happened
    assert sorted(res.rendered) == list(range(6)) and not res.failed
    assert [r["index"] for r in manifest(tmp_path / "d")] == list(range(6))


def test_a_chunk_that_keeps_failing_is_left_for_the_resume(tmp_path, ray_cluster):
    d = tmp_path / "d"
    with pytest.raises(dataset.DatasetError, match=r"1 image\(s\) failed \(3\); re-run"):
        dataset.make_dataset(POINT, 6, [VARY], d, res="16x16", spp=2, ray="local", chunk=1, progress=False,
                             log=None, fail_once="always:3")
    assert [r["index"] for r in manifest(d)] == [0, 1, 2, 4, 5]
    res = dataset.make_dataset(POINT, 6, [VARY], d, res="16x16", spp=2, progress=False, log=None)
    assert res.rendered == [3] and res.skipped == 5
    assert [r["index"] for r in manifest(d)] == list(range(6))


def test_an_interrupted_run_resumes_without_rerendering(tmp_path, capsys):
    """Interrupted after 3 images (plus the debris of a kill: a torn manifest line, an image written
    without its line, a temporary file): the re-run renders the other 3 only."""
    d = tmp_path / "d"

    def stop_after_3(rec):
        if rec["index"] == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        dataset.make_dataset(POINT, 6, [VARY], d, res="16x16", spp=2, progress=False, log=None,
                             on_image=stop_after_3)
    assert [r["index"] for r in manifest(d)] == [0, 1, 2]
    first = [(d / dataset.image_file(i)).stat() for i in range(3)]
    with open(d / dataset.MANIFEST, "a") as f:
        f.write('{"index": 4, "file": "images/0000')
    (d / dataset.image_file(5)).write_bytes(b"not an exr: written without its manifest line")
    (d / "images" / ".000004.exr.x1y2.exr.tmp").write_bytes(b"half")
    rc, out, err = cli(capsys, "dataset", POINT, "--count", 6, "--vary", VARY, "--res", "16x16", "--spp", 2,
                       "--png", "-o", d)
    assert rc == 0 and "3 images rendered" in out and "3 already there" in out, (out, err)
    assert [r["index"] for r in manifest(d)] == list(range(6))
    for st, i in zip(first, range(3)):
        now = (d / dataset.image_file(i)).stat()
        assert (now.st_ino, now.st_mtime_ns) == (st.st_ino, st.st_mtime_ns), i
    assert not list((d / "images").glob(".*.tmp"))
    assert images(d, 6)[5].shape == (16, 16, 3)
    assert all((d / f"previews/{i:06d}.png").is_file() for i in range(3, 6))
    # a complete dataset: nothing to do; the same images as a run in one go
    run(capsys, d)
    run(capsys, tmp_path / "once")
    assert settled(manifest(tmp_path / "once")) == [{k: v for k, v in r.items() if k != "png"}
                                                     for r in settled(manifest(d))]


def test_other_settings_in_the_same_directory_are_refused(tmp_path, capsys):
    run(capsys, tmp_path / "d", 1)
    rc, _, err = cli(capsys, "dataset", POINT, "--count", 2, "--vary", VARY, *TINY, "--seed", 1,
                     "-o", tmp_path / "d")
    assert rc == 2 and "other settings (seed: 0 there, 1 now)" in err and len(err.splitlines()) == 1, err
    assert len(manifest(tmp_path / "d")) == 1


def test_scale_is_a_factor_on_sigma_t(tmp_path, capsys):
    """``scale`` (a plain float in Mitsuba, baked into kernels) is applied through sigma_t: the image
    of scale 2 equals the scene loaded with scale 2."""
    from mitsuba_airlight.tools.render import load_scene_info, render_image
    rc, _, err = cli(capsys, "dataset", POINT, "--count", 1, "--vary", "scale=2:2", *TINY, "-o", tmp_path / "d")
    assert rc == 0, err
    rec = manifest(tmp_path / "d")[0]
    scene, _ = load_scene_info(POINT, spp=2, res="16x16", params={"scale": "2"})
    np.testing.assert_allclose(images(tmp_path / "d", 1)[0], render_image(scene, 2, rec["seed"]),
                               rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("vary,message", [
    ("density=0:1", "unknown parameter 'density'"),
    ("sigma_t=0.5:0.1", "sigma_t=0.5:0.1: LO > HI"),
    ("sigma_t=0:1:log", "a log range needs 0 < LO"),
    ("sigma_t=0.1", "is not of the form NAME=LO:HI"),
    ("sigma_t=0.1:0.2:lin", "is not of the form NAME=LO:HI"),
    ("sigma_t=a:b", "bound 'a' is not a number"),
    ("albedo=0.5:1.5", "albedo must be in [0, 1]"),
    ("g=0:0.5", "the scene has no parameter 'g'"),
    ("position=0:1", "a position needs X/Y/Z bounds"),
    ("sensor.near_clip=0.1:1", "is a plain float, baked into the kernels"),
    ("albedo=0.5:0.6,albedo=0.6:0.7", "--vary albedo is given twice"),
], ids=["unknown", "lo>hi", "log<=0", "no-range", "not-log", "nan", "albedo>1", "absent", "vector",
        "plain", "twice"])
def test_bad_vary_is_a_one_line_error(tmp_path, capsys, vary, message):
    rc, _, err = cli(capsys, "dataset", POINT, "--count", 2, "--vary", vary, *TINY, "-o", tmp_path / "d")
    lines = [ln for ln in err.splitlines() if ln.startswith("airlight: error:")]
    assert rc == 2 and len(lines) == 1 and message in lines[0], err
    assert not (tmp_path / "d").exists()  # checked before anything is written or rendered
