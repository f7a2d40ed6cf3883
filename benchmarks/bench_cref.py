"""Compile benchmarks/c_reference.c with the system C compiler and call it through ctypes."""

from __future__ import annotations

import ctypes
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
SOURCE = HERE / "c_reference.c"
FLAGS = ["-O2", "-shared", "-fPIC"]

_dbl = ctypes.c_double
_ptr = ctypes.POINTER(ctypes.c_double)


def compiler() -> str | None:
    for name in (os.environ.get("CC"), "gcc", "cc"):
        if name and shutil.which(name):
            return name
    return None


def compiler_version() -> str:
    cc = compiler()
    if cc is None:
        return "none"
    out = subprocess.run([cc, "--version"], capture_output=True, text=True, check=False)
    return out.stdout.splitlines()[0] if out.stdout else cc


class CReference:
    """The compiled loops: ``kf(...)`` and ``steady(...)`` on float64 numpy buffers."""

    def __init__(self, out_dir: Path) -> None:
        cc = compiler()
        if cc is None:
            raise RuntimeError("no C compiler (gcc or cc) on PATH")
        out_dir.mkdir(parents=True, exist_ok=True)
        lib = out_dir / "c_reference.so"
        cmd = [cc, *FLAGS, "-o", str(lib), str(SOURCE)]
        subprocess.run(cmd, check=True, capture_output=True, text=True)
        self.command = " ".join([Path(cc).name, *FLAGS, "c_reference.c"])
        self._lib = ctypes.CDLL(str(lib))
        self._lib.kf_scalar.restype = None
        self._lib.kf_scalar.argtypes = [ctypes.c_int64, *([_dbl] * 8), _ptr, _ptr, _ptr, _ptr]
        self._lib.ss_scalar.restype = None
        self._lib.ss_scalar.argtypes = [ctypes.c_int64, *([_dbl] * 6), _ptr, _ptr, _ptr]

    @staticmethod
    def _p(arr: np.ndarray):
        assert arr.dtype == np.float64 and arr.flags.c_contiguous
        return arr.ctypes.data_as(_ptr)

    def kf(self, a, b, c, d, q, r, x0, p0, y, u, xp=None, pp=None):
        """Time-varying scalar Kalman predictor; returns ``(xp, pp)``, each (N+1,)."""
        n = y.shape[0]
        xp = np.empty(n + 1) if xp is None else xp
        pp = np.empty(n + 1) if pp is None else pp
        self._lib.kf_scalar(n, a, b, c, d, q, r, x0, p0, self._p(y), self._p(u), self._p(xp),
                            self._p(pp))
        return xp, pp

    def steady(self, a, b, c, d, gain, x0, y, u, xp=None):
        """Constant-gain scalar predictor; returns ``xp`` (N+1,)."""
        n = y.shape[0]
        xp = np.empty(n + 1) if xp is None else xp
        self._lib.ss_scalar(n, a, b, c, d, gain, x0, self._p(y), self._p(u), self._p(xp))
        return xp
