#!/usr/bin/env bash
# Build MinkowskiEngine 0.5.4 (CPU only) from its PyPI sdist into a venv OUTSIDE the repository.
# MinkowskiEngine is only an oracle for parity fixtures and benchmarks; mosmap never imports it.
# `pip install MinkowskiEngine` fails with current Python/torch, so this script applies the patches
# the build needs, one step each. Takes ~12 minutes on 2 cores.
#   bash tools/build_minkowski.sh [VENV_DIR]
# VENV_DIR defaults to $MOSMAP_ME_VENV, else ../me-venv beside the checkout (where tools/parity.py
# looks); the sources build in $MOSMAP_ME_BUILD_DIR (default: a new temporary folder).
set -euo pipefail

ROOT="$(cd "$(dirname "$0")/.." && pwd)"
VENV="${1:-${MOSMAP_ME_VENV:-$ROOT/../me-venv}}"
WORK="${MOSMAP_ME_BUILD_DIR:-$(mktemp -d)}"
export MAX_JOBS="${MAX_JOBS:-2}"

echo "== system BLAS (libopenblas-dev)"
if ! dpkg -s libopenblas-dev >/dev/null 2>&1; then
    apt-get update
    apt-get install -y libopenblas-dev
fi

echo "== venv $VENV"
if [ ! -x "$VENV/bin/python" ]; then
    python3 -m venv "$VENV"
fi
"$VENV/bin/pip" install torch==2.13.0 numpy ninja setuptools wheel

echo "== sdist (metadata needs torch and BLAS present, and numpy.distutils needs stdlib distutils)"
export SETUPTOOLS_USE_DISTUTILS=stdlib
rm -rf "$WORK"
mkdir -p "$WORK"
cd "$WORK"
"$VENV/bin/pip" download --no-deps --no-build-isolation --no-binary :all: MinkowskiEngine==0.5.4 -d .
tar xzf MinkowskiEngine-0.5.4.tar.gz
cd MinkowskiEngine-0.5.4

echo "== patch 1: collections.Sequence moved to collections.abc (removed from collections in Python 3.10)"
sed -i 's/^from collections import Sequence, namedtuple$/from collections import namedtuple\nfrom collections.abc import Sequence/' \
    MinkowskiEngine/MinkowskiKernelGenerator.py
grep -rl "^from collections import Sequence$" --include=*.py . | while read -r f; do
    sed -i 's/^from collections import Sequence$/from collections.abc import Sequence/' "$f"
    echo "   patched $f"
done
if grep -rn "from collections import.*Sequence" --include=*.py .; then
    echo "unpatched collections.Sequence imports remain" >&2
    exit 1
fi

echo "== build (CPU only, OpenBLAS, MAX_JOBS=$MAX_JOBS) and install"
# Verified as written; note that `install` compiles the 13 sources once more (about 5 minutes on 2 cores).
"$VENV/bin/python" setup.py build_ext --blas=openblas --cpu_only
"$VENV/bin/python" setup.py install --blas=openblas --cpu_only

echo "== smoke test"
cd /
"$VENV/bin/python" -c "import MinkowskiEngine as ME; print('MinkowskiEngine', ME.__version__)"
