"""The compiled core (mos/sparse/_core, C++ built by scikit-build-core on `pip install -e .`), loaded once.

It holds the CPU hot loops of the sparse conv: the fused pair accumulation (forward and grad_x; the stride-2 and
transposed convs in inference), the pairs' weight gradient, the kernel-map merge walk and the voxel sets' radix
sort (unique_inverse). It checks its arguments' shapes and row indices and raises ValueError on bad ones. The
pure-torch path in mos.sparse is the reference the tests compare it with and the one other devices run.
"""

from __future__ import annotations

import functools
import types


@functools.cache
def core() -> types.ModuleType:
    """mos.sparse._core, or an ImportError saying how to build it."""
    try:
        from mos.sparse import _core
    except ImportError as error:
        raise ImportError(
            "mosmap's compiled core (mos.sparse._core) is not built: run `pip install -e .` in the checkout "
            f"(it needs a C++ compiler: Debian/Ubuntu `apt-get install g++`) ({error})"
        ) from error
    return _core
