#!/usr/bin/env bash
# One-time (idempotent) set-up: a virtual environment in .venv with the package, its test extra and
# its cluster extra (Ray, for `airlight dataset --ray` and its tests),
# and a libLLVM that Dr.Jit 1.5 can use (>= 18; 14/15 abort inside Mitsuba's own kernels on AVX-512).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
stamp=.venv/.airlight-installed
if [ ! -x .venv/bin/python ]; then
    echo "[setup] creating .venv"
    "$PY" -m venv .venv
fi
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
    echo "[setup] installing mitsuba-airlight and its test and cluster extras into .venv"
    .venv/bin/python -m pip install -q --upgrade pip >/dev/null
    .venv/bin/python -m pip install -q -e '.[test,cluster]'
    touch "$stamp"
fi
# Which libLLVM does Dr.Jit load? (Imported without a variant, so nothing is compiled yet.)
llvm_major() {
    .venv/bin/python - <<'PY' 2>/dev/null || echo 0
import drjit as dr
v = dr.detail.llvm_version() if dr.has_backend(dr.JitBackend.LLVM) else None
print(v[0] if v else 0)
PY
}
major=$(llvm_major)
if [ "$major" -lt 18 ]; then
    echo "[setup] Dr.Jit loads libLLVM $major (need >= 18): installing Debian's libllvm19"
    if [ "$(id -u)" -ne 0 ] && ! command -v sudo >/dev/null; then
        echo "[setup] ERROR: need root (or sudo) to run 'apt-get install libllvm19'" >&2; exit 1
    fi
    SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO=sudo
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq libllvm19 >/dev/null
    major=$(llvm_major)
    if [ "$major" -lt 18 ]; then
        echo "[setup] ERROR: Dr.Jit still loads libLLVM $major after installing libllvm19;" \
             "set DRJIT_LIBLLVM_PATH=/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1" >&2
        exit 1
    fi
fi
echo "[setup] ok: libLLVM $major"
