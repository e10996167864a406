"""Image and metadata output: float EXR, tone-mapped sRGB PNG and JSON, all written atomically.

Every writer
  * refuses to replace an existing file unless ``force=True`` (:class:`OutputExistsError`, a
    :class:`FileExistsError`; the CLI adds the ``--force`` hint to its message),
  * raises :class:`OutputDirectoryError` (a :class:`FileNotFoundError`) naming the path when the parent
    directory does not exist, unless ``create_dirs=True`` (used for ``-o DIR`` outputs),
  * writes into a temporary file in the destination directory and moves it into place with
    :func:`os.replace` (``force=True``) or :func:`os.link` (no-clobber), so a reader never sees a
    half-written file and an interrupted write leaves the old file untouched.

PNG tone mapping (:func:`tonemap`): linear radiance × exposure, then the extended Reinhard curve
``y = x (1 + x / w²) / (1 + x)`` per channel (``w`` = white point: inputs ≥ ``w`` map to 1; bright
coloured lamps desaturate towards white as on film), or a plain clip, then the sRGB transfer function
(``colour.cctf_encoding``) and 8-bit quantisation. The default exposure maps the 99.5th percentile of
the luminance to 1 (so halos near lamps do not crush the fog); pass ``exposure`` to fix it.
"""
from __future__ import annotations

import json
import os
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Mapping

import numpy as np

#: Rec.709 / linear sRGB luminance weights
LUMINANCE = np.array([0.2126, 0.7152, 0.0722], dtype=np.float64)


def _current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_FILE_MODE = 0o666 & ~_current_umask()


class OutputDirectoryError(FileNotFoundError):
    """The directory an output file should go into does not exist."""


class OutputExistsError(FileExistsError):
    """An output file exists and replacing it was not asked for (``force=False``)."""

    def __init__(self, path):
        super().__init__(f"output '{path}' already exists")
        self.path = Path(path)

    def __reduce__(self):
        return type(self), (self.path,)


# ---------------------------------------------------------------------------------------------
# atomic writes
# ---------------------------------------------------------------------------------------------
def check_writable(path, force: bool = False, create_dirs: bool = False) -> Path:
    """Validate an output path before any expensive work: raise :class:`OutputExistsError` if it exists
    and ``force`` is false, :class:`OutputDirectoryError` if its directory is missing (or create the
    directory when ``create_dirs``). Returns the path as a :class:`Path`."""
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if path.is_dir():
        raise IsADirectoryError(f"output '{path}' is a directory, not a file")
    if not parent.is_dir():
        if parent.exists():
            raise OutputDirectoryError(f"cannot write '{path}': '{parent}' is not a directory")
        if not create_dirs:
            raise OutputDirectoryError(
                f"cannot write '{path}': output directory '{parent}' does not exist (create it first)")
        parent.mkdir(parents=True, exist_ok=True)
    if path.exists() and not force:
        raise OutputExistsError(path)
    return path


@contextmanager
def atomic_path(path, force: bool = False, create_dirs: bool = False, suffix: str = ""):
    """Context manager yielding a temporary file name next to ``path``; on a clean exit the file is
    moved to ``path`` atomically (replacing it only if ``force``), on an exception it is removed."""
    path = check_writable(path, force=force, create_dirs=create_dirs)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=(suffix or path.suffix) + ".tmp",
                               dir=path.parent if str(path.parent) else ".")
    os.close(fd)
    try:
        os.chmod(tmp, _FILE_MODE)  # mkstemp creates 0600; give the usual permissions
        yield tmp
        if force:
            os.replace(tmp, path)
        else:
            try:  # no-clobber: link fails if the destination appeared meanwhile
                os.link(tmp, path)
            except FileExistsError:
                raise OutputExistsError(path) from None
            except OSError:  # file systems without hard links
                if path.exists():
                    raise OutputExistsError(path) from None
                os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def write_bytes(path, data: bytes, force: bool = False, create_dirs: bool = False) -> Path:
    with atomic_path(path, force=force, create_dirs=create_dirs) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
    return Path(path)


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def write_json(path, obj, force: bool = False, create_dirs: bool = False) -> Path:
    """Write ``obj`` as indented JSON (NumPy scalars/arrays and paths converted), atomically."""
    text = json.dumps(obj, indent=2, sort_keys=False, default=_json_default, allow_nan=True) + "\n"
    return write_bytes(path, text.encode("utf-8"), force=force, create_dirs=create_dirs)


# ---------------------------------------------------------------------------------------------
# EXR
# ---------------------------------------------------------------------------------------------
def channel_names(n: int) -> list[str]:
    """Channel names for an image with ``n`` channels: Y; Y,A; R,G,B; R,G,B,A; else C0, C1, ..."""
    return {1: ["Y"], 2: ["Y", "A"], 3: ["R", "G", "B"], 4: ["R", "G", "B", "A"]}.get(
        n, [f"C{i}" for i in range(n)])


def _as_hwc(a, name="image") -> np.ndarray:
    a = np.asarray(a, dtype=np.float32)
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim != 3:
        raise ValueError(f"{name}: expected an (H, W) or (H, W, C) array, got shape {a.shape}")
    return a


def write_exr(path, image, header: Mapping[str, str] | None = None, force: bool = False,
              create_dirs: bool = False) -> Path:
    """Write a float32 EXR (ZIP compression).

    ``image``: an (H, W, C) / (H, W) array -> channels R,G,B (A) or Y; or a dict ``layer -> array``
    -> channels ``layer.R``, ``layer.G``, ... (the layer name ``""`` gives bare channel names).
    ``header``: extra string attributes (integrator settings, timing, ...), stored as EXR string
    attributes and returned by :func:`read_exr`.
    """
    import OpenEXR

    layers = image if isinstance(image, Mapping) else {"": image}
    channels, shape = {}, None
    for layer, arr in layers.items():
        arr = _as_hwc(arr, f"layer '{layer}'")
        if shape is None:
            shape = arr.shape[:2]
        elif arr.shape[:2] != shape:
            raise ValueError(f"layer '{layer}' has size {arr.shape[:2]}, expected {shape}")
        for c, cname in enumerate(channel_names(arr.shape[2])):
            channels[f"{layer}.{cname}" if layer else cname] = np.ascontiguousarray(arr[..., c])
    hdr = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    for k, v in (header or {}).items():
        if k in hdr or k in ("channels", "dataWindow", "displayWindow"):
            raise ValueError(f"header key '{k}' is reserved by OpenEXR")
        hdr[str(k)] = str(v)
    with atomic_path(path, force=force, create_dirs=create_dirs, suffix=".exr") as tmp:
        with OpenEXR.File(hdr, channels) as f:
            f.write(tmp)
    return Path(path)


_ORDER = {"R": 0, "G": 1, "B": 2, "Y": 0, "A": 9}


def read_exr_layers(path) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """Read an EXR: ``({layer: (H, W, C) float32}, {string header attributes})``. Bare channels
    (R, G, B / Y) form the layer ``""``; channels are ordered R,G,B,A / Y,A / others by name."""
    import OpenEXR

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no such EXR file: '{path}'")
    with OpenEXR.File(str(path), separate_channels=True) as f:
        header = {k: v for k, v in f.header().items() if isinstance(v, str)}
        chans = {k: np.asarray(v.pixels, dtype=np.float32) for k, v in f.channels().items()}
    groups: dict[str, list[tuple[str, np.ndarray]]] = {}
    for name, px in chans.items():
        layer, _, c = name.rpartition(".")
        groups.setdefault(layer, []).append((c, px))
    layers = {}
    for layer, items in groups.items():
        items.sort(key=lambda t: (_ORDER.get(t[0], 5), t[0]))
        layers[layer] = np.stack([px for _, px in items], axis=-1)
    return layers, header


def read_exr(path, layer: str | None = None) -> tuple[np.ndarray, dict[str, str]]:
    """Read one layer of an EXR as ``((H, W, C) float32 array, header)``; by default the bare
    channels (R,G,B or Y), or the only layer of a single-layer file."""
    layers, header = read_exr_layers(path)
    if layer is None:
        if "" in layers:
            layer = ""
        elif len(layers) == 1:
            layer = next(iter(layers))
        else:
            raise KeyError(f"'{path}' has several layers ({', '.join(sorted(layers))}); pick one")
    if layer not in layers:
        raise KeyError(f"'{path}' has no layer '{layer}' (layers: {', '.join(sorted(layers)) or 'none'})")
    return layers[layer], header


# ---------------------------------------------------------------------------------------------
# tone mapping and PNG
# ---------------------------------------------------------------------------------------------
def luminance(rgb) -> np.ndarray:
    """Rec.709 luminance of an (H, W, 3) image; a 1-channel image is returned as is (H, W)."""
    a = np.asarray(rgb, dtype=np.float64)
    if a.ndim == 3 and a.shape[2] == 1:
        return a[..., 0]
    if a.ndim == 2:
        return a
    return a[..., :3] @ LUMINANCE


def auto_exposure(rgb, percentile: float = 99.5, target: float = 1.0) -> float:
    """Exposure multiplier mapping the ``percentile``-th percentile of the luminance to ``target``
    (1 if the image is black)."""
    y = luminance(rgb)
    y = y[np.isfinite(y)]
    p = float(np.percentile(y, percentile)) if y.size else 0.0
    if not p > 0:
        p = float(y.max()) if y.size and y.max() > 0 else 0.0
    return target / p if p > 0 else 1.0


def to_rgb3(img) -> np.ndarray:
    """(H, W, C) -> (H, W, 3): grey for 1/2 channels, the first 3 otherwise."""
    a = _as_hwc(img)
    if a.shape[2] < 3:
        return np.repeat(a[..., :1], 3, axis=2)
    return a[..., :3]


def tonemap(rgb, exposure: float | None = None, method: str = "reinhard", white: float = 4.0) -> np.ndarray:
    """Linear radiance -> display-referred linear values in [0, 1] (see the module docstring)."""
    x = to_rgb3(rgb).astype(np.float64)
    x = np.nan_to_num(x, nan=0.0, posinf=white, neginf=0.0)
    x = np.maximum(x, 0.0) * (auto_exposure(x) if exposure is None else float(exposure))
    if method == "reinhard":
        x = x * (1.0 + x / (white * white)) / (1.0 + x)
    elif method != "clip":
        raise ValueError(f"unknown tone mapping '{method}' (use 'reinhard' or 'clip')")
    return np.clip(x, 0.0, 1.0)


def to_srgb8(rgb, exposure: float | None = None, method: str = "reinhard", white: float = 4.0) -> np.ndarray:
    """Tone map, sRGB-encode (colour-science) and quantise to uint8 (H, W, 3)."""
    import colour

    y = tonemap(rgb, exposure=exposure, method=method, white=white)
    enc = np.asarray(colour.cctf_encoding(y, function="sRGB"))
    return np.clip(np.round(enc * 255.0), 0, 255).astype(np.uint8)


def write_png(path, rgb, exposure: float | None = None, method: str = "reinhard", white: float = 4.0,
              force: bool = False, create_dirs: bool = False) -> Path:
    """Write a tone-mapped 8-bit sRGB PNG of linear ``rgb`` (see :func:`tonemap`), atomically."""
    import matplotlib.image as mpimg

    px = to_srgb8(rgb, exposure=exposure, method=method, white=white)
    with atomic_path(path, force=force, create_dirs=create_dirs, suffix=".png") as tmp:
        mpimg.imsave(tmp, px, format="png")
    return Path(path)


def read_png(path) -> np.ndarray:
    """Read a PNG as an (H, W, C) uint8 array (tests and previews)."""
    import matplotlib.image as mpimg

    a = mpimg.imread(str(path))
    if a.dtype != np.uint8:
        a = np.clip(np.round(a * 255.0), 0, 255).astype(np.uint8)
    return a
