#!/usr/bin/env bash
# Reference environment for tools/vdbfusion_parity.py and benchmarks/bench_tsdf.py (not needed by CI):
# a Python 3.10 venv with vdbfusion 0.1.6 (wheels only up to 3.10; segfaults with numpy 2), and Debian's
# python3-openvdb, which reads the grids vdbfusion writes (its wheels have no pyopenvdb).
# Usage: tools/setup_vdbfusion_venv.sh [VENV_DIR]   (needs a Python 3.10 and root for apt)
#   VENV_DIR          default $MOSMAP_VDB_VENV, else ../vdb-venv beside the checkout (where tools/parity.py looks)
#   MOSMAP_PYTHON310  the Python 3.10 to build the venv from (default: python3.10 on PATH, else pyenv's
#                     newest 3.10)
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
venv="${1:-${MOSMAP_VDB_VENV:-$root/../vdb-venv}}"
python310="${MOSMAP_PYTHON310:-$(command -v python3.10 || true)}"
if [ -z "$python310" ] && command -v pyenv >/dev/null; then
    newest="$(ls "$(pyenv root)/versions" | grep -E '^3\.10\.[0-9]+$' | sort -t. -k3 -n | tail -1 || true)"
    [ -n "$newest" ] && python310="$(pyenv root)/versions/$newest/bin/python"
fi
if [ -z "$python310" ]; then
    echo "no Python 3.10 found: set MOSMAP_PYTHON310" >&2
    exit 1
fi
if [ ! -x "$venv/bin/python" ]; then
    "$python310" -m venv "$venv"
fi
"$venv/bin/python" -m pip install -q "numpy<2" "vdbfusion==0.1.6"
sys_python="${MOSMAP_PYOPENVDB_PYTHON:-/usr/bin/python3}"
if ! "$sys_python" -c "import pyopenvdb" 2>/dev/null; then
    apt-get update -q
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q python3-openvdb python3-numpy
fi
"$venv/bin/python" -c "import vdbfusion, numpy; print('vdbfusion', vdbfusion.__version__, 'numpy', numpy.__version__)"
"$sys_python" -c "import pyopenvdb; print('pyopenvdb', pyopenvdb.LIBRARY_VERSION)"
