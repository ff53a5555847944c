#!/usr/bin/env bash
# Reference environment for tools/vdbfusion_parity.py and benchmarks/bench_tsdf.py (not needed by CI):
# a Python 3.10 venv with vdbfusion 0.1.6 (wheels only up to 3.10; segfaults with numpy 2), and Debian's
# python3-openvdb, which reads the grids vdbfusion writes (its wheels have no pyopenvdb).
# Usage: tools/setup_vdbfusion_venv.sh [VENV_DIR]   (default /work/vdb-venv; needs pyenv's 3.10 and root)
set -euo pipefail
venv="${1:-/work/vdb-venv}"
python310="$(pyenv root)/versions/3.10.13/bin/python"
if [ ! -x "$venv/bin/python" ]; then
    "$python310" -m venv "$venv"
fi
"$venv/bin/python" -m pip install -q "numpy<2" "vdbfusion==0.1.6" "trimesh>=4.0"
if ! /usr/bin/python3 -c "import pyopenvdb" 2>/dev/null; then
    apt-get update -q
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q python3-openvdb python3-numpy
fi
"$venv/bin/python" -c "import vdbfusion, numpy; print('vdbfusion', vdbfusion.__version__, 'numpy', numpy.__version__)"
/usr/bin/python3 -c "import pyopenvdb; print('pyopenvdb', pyopenvdb.LIBRARY_VERSION)"
