"""BLAS's matrix product called from compiled kernels, row-major, into buffers they own.

numba's ``np.dot`` allocates its result on every call. The covariance recursion of a larger
model wants products accumulated into buffers of the kernel or into its outputs (``gemm`` with
``beta``, on leading blocks of a buffer), so that a step allocates nothing. ``gemm`` is called
here through scipy's ``cython_blas``, the library numba's own ``np.dot`` uses, and so is
``trsm``, the triangular solve that inverts a Cholesky factor. (LAPACK's
``potrf`` and ``potri`` were tried for the innovation covariance's inverse and dropped: in
OpenBLAS they round differently when two threads call them at once, measured, and a batch on two
threads must give the one-thread bits. A Cholesky-factored time update through ``trmm`` and
``syrk`` measured slower than two products at 16 to 64 states.)

The routines' addresses are not compiled into the kernels: they change from process to process,
and a kernel holding one could not be cached on disk. :func:`routines` gives them as an array
that the caller passes in, and :func:`_fortran_call` jumps to one at run time.

Fortran reads matrices by columns. A C-contiguous (row-major) matrix read by columns is its
transpose, so ``gemm`` swaps the operands to compute the row-major product; leading dimensions
are the arrays' row lengths (``X.shape[1]``), so it may act on the leading ``m x k`` block of a
larger buffer. An operand numba does not know to be C-contiguous (a view of some columns, a
broadcast array) is refused when the kernel compiles: its rows would be read wrong.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
from llvmlite import ir
from numba.core import cgutils, errors, types
from numba.extending import get_cython_function_address, intrinsic

from ._kernels import kernel_jit

__all__ = ["gemm", "routines", "solve_lower", "threads"]

# positions in the array :func:`routines` returns
GEMM, TRSM = range(2)
_NAMES = (("blas", "dgemm"), ("blas", "dtrsm"))

_jit = kernel_jit()


@functools.cache
def routines() -> np.ndarray:
    """The routines' addresses in this process, int64 in the order of ``_NAMES``.

    Examples
    --------
    >>> routines().shape
    (2,)
    """
    return np.array([get_cython_function_address(f"scipy.linalg.cython_{lib}", name)
                     for lib, name in _NAMES], dtype=np.int64)


# Up to this many states one BLAS thread is fastest: a step's products are too small to share
# (measured on the Kalman filter with gaps: 2.1x faster at n = 16, 1.2x at 64, 0.9x at 128 on
# two cores), and the batched kernels already run one series per core.
ONE_THREAD_BELOW = 128


@functools.cache
def _thread_setter() -> Callable[[int], int] | None:
    """OpenBLAS's ``openblas_set_num_threads_local`` (this thread only; it returns the previous
    count) in the library behind ``cython_blas``, or None for a BLAS without it."""
    import scipy.linalg.cython_blas as cython_blas

    try:
        setter = ctypes.CDLL(cython_blas.__file__).openblas_set_num_threads_local
    except (OSError, AttributeError):
        return None
    setter.restype = ctypes.c_int
    setter.argtypes = [ctypes.c_int]
    return setter


@contextlib.contextmanager
def threads(n: int) -> Iterator[None]:
    """Run the block with one BLAS thread on the calling thread when the model's ``n`` states
    are below :data:`ONE_THREAD_BELOW`, and restore the count after; a no-op otherwise or for
    a BLAS that cannot set a thread's count.

    Examples
    --------
    >>> with threads(16):
    ...     pass
    """
    setter = _thread_setter() if n < ONE_THREAD_BELOW else None
    if setter is None:
        yield
        return
    previous = setter(1)
    try:
        yield
    finally:
        setter(previous)


@intrinsic
def _fortran_call(typingctx: Any, address: Any, args: Any) -> Any:
    """Call the Fortran-convention routine at ``address`` with every argument by reference:
    an array as its data pointer, a uint8 as a character, another integer as a 32-bit
    ``int`` (scipy's BLAS interface) and a float as a double."""
    if not isinstance(address, types.Integer) or not isinstance(args, types.BaseTuple):
        return None
    for ty in args:
        if isinstance(ty, types.Array) and ty.layout != "C":
            raise errors.TypingError(f"a BLAS operand must be C-contiguous, got {ty}")

    def codegen(context: Any, builder: Any, signature: Any, llargs: Any) -> Any:
        byte_ptr = ir.IntType(8).as_pointer()
        pointers = []
        for i, ty in enumerate(signature.args[1]):
            value = builder.extract_value(llargs[1], i)
            if isinstance(ty, types.Array):
                data = context.make_array(ty)(context, builder, value).data
                pointers.append(builder.bitcast(data, byte_ptr))
                continue
            if isinstance(ty, types.Integer) and ty.bitwidth == 8:
                slot = cgutils.alloca_once(builder, ir.IntType(8))
                builder.store(value, slot)
            elif isinstance(ty, types.Integer):
                slot = cgutils.alloca_once(builder, ir.IntType(32))
                builder.store(builder.trunc(value, ir.IntType(32)), slot)
            else:
                slot = cgutils.alloca_once(builder, ir.DoubleType())
                builder.store(context.cast(builder, value, ty, types.float64), slot)
            pointers.append(builder.bitcast(slot, byte_ptr))
        callee = ir.FunctionType(ir.VoidType(), [byte_ptr] * len(pointers))
        target = builder.inttoptr(llargs[0], callee.as_pointer())
        builder.call(target, pointers)
        return context.get_dummy_value()

    return types.void(address, args), codegen


_N = np.uint8(ord("N"))
_T = np.uint8(ord("T"))
_U = np.uint8(ord("U"))
_R = np.uint8(ord("R"))


@_jit
def gemm(blas, trans_a, trans_b, m, n, k, alpha, A, B, beta, C):
    """``C[:m, :n] = alpha op(A) op(B) + beta C[:m, :n]``, ``op(X)`` being X or X' as the flag
    says and ``op(A)`` ``m x k``: column-major that is ``C' = op(B)' op(A)'``, the same flags
    with the operands swapped."""
    if m == 0 or n == 0:
        return
    # (an int alpha or beta would be passed as a 32-bit int: the floats are made here)
    _fortran_call(blas[GEMM], (_T if trans_b else _N, _T if trans_a else _N, n, m, k,
                               float(alpha), B, B.shape[1], A, A.shape[1], float(beta), C,
                               C.shape[1]))


@_jit
def solve_lower(blas, n, m, L, B):
    """``B[:n, :m] = L^-1 B`` in place, ``L`` the lower triangle of ``L[:n, :n]``: column-major,
    ``B' = B' (L')^-1`` with ``L'`` the upper triangle read from the right."""
    if n == 0 or m == 0:
        return
    _fortran_call(blas[TRSM], (_R, _U, _N, _N, m, n, 1.0, L, L.shape[1], B, B.shape[1]))
