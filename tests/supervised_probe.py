"""Run by the supervisor in test_supervisor.py: writes, as JSON, what a supervised child computes with.

Its BLAS libraries' thread counts and kernels (numpy's OpenBLAS through threadpoolctl, CasADi's
bundled OpenBLAS through its own API, once IPOPT has loaded it), numpy's dispatched CPU features
and the environment variables that matter.
"""

from __future__ import annotations

import ctypes
import json
import os
import sys
from pathlib import Path

import casadi as ca
import numpy as np
from numpy._core._multiarray_umath import __cpu_features__
from threadpoolctl import threadpool_info


def casadi_blas_threads() -> int:
    x = ca.MX.sym("x")
    ca.nlpsol("probe", "ipopt", {"x": x, "f": x**2}, {"ipopt.print_level": 0, "print_time": False})
    library = Path(ca.__file__).parent / "libcasadi-tp-openblas.so.0"
    return int(ctypes.CDLL(str(library)).openblas_get_num_threads())


def main() -> None:
    np.dot(np.ones(64), np.ones(64))
    report = {
        "casadi_blas_threads": casadi_blas_threads(),
        "threadpools": [
            {k: lib.get(k) for k in ("internal_api", "num_threads", "architecture", "filepath")}
            for lib in threadpool_info()
        ],
        "x86_v4": bool(__cpu_features__.get("X86_V4", False)),
        "env": {k: os.environ.get(k) for k in ("PYTHONPATH", "PYTHONHASHSEED", "NAVSTACK_PROBE_MARK")},
    }
    Path(sys.argv[1]).write_text(json.dumps(report))


if __name__ == "__main__":
    main()
