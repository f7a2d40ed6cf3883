"""The row-major BLAS product equals numpy's, on whole arrays and leading blocks."""

import numba as nb
import numpy as np
import pytest

from xhat import _blas


@nb.njit
def _gemm(blas, ta, tb, m, n, k, alpha, A, B, beta, C):
    _blas.gemm(blas, ta, tb, m, n, k, alpha, A, B, beta, C)


@pytest.mark.parametrize("ta", [False, True])
@pytest.mark.parametrize("tb", [False, True])
def test_gemm_is_the_row_major_product_of_leading_blocks(ta, tb):
    rng = np.random.default_rng(int(ta) + 2 * int(tb))
    m, n, k = 5, 3, 4
    # buffers larger than the blocks: leading dimensions are the row strides
    A = rng.standard_normal((k + 2, m + 1) if ta else (m + 1, k + 2))
    B = rng.standard_normal((n + 3, k + 1) if tb else (k + 1, n + 3))
    C = rng.standard_normal((m + 2, n + 2))
    opA = (A[:k, :m].T if ta else A[:m, :k])
    opB = (B[:n, :k].T if tb else B[:k, :n])
    want = C.copy()
    want[:m, :n] = 2.0 * opA @ opB - 0.5 * C[:m, :n]
    _gemm(_blas.routines(), ta, tb, m, n, k, 2.0, A, B, -0.5, C)
    np.testing.assert_allclose(C, want, rtol=1e-13, atol=1e-13)


def test_an_empty_product_leaves_its_target_alone():
    C = np.ones((3, 3))
    _gemm(_blas.routines(), False, False, 0, 3, 2, 1.0, np.ones((3, 2)), np.ones((2, 3)), 0.0,
          C)
    assert np.all(C == 1.0)


def test_the_thread_count_is_one_inside_and_restored_after():
    setter = _blas._thread_setter()
    if setter is None:  # a BLAS without per-thread counts: the block runs as it is
        with _blas.threads(4):
            pass
        return
    before = setter(3)
    try:
        with _blas.threads(16):
            inside = setter(1)
        after = setter(3)
        with _blas.threads(_blas.ONE_THREAD_BELOW):  # a large model keeps the library's count
            large = setter(3)
    finally:
        setter(before)
    assert (inside, after, large) == (1, 3, 3)


def test_the_count_is_restored_when_the_block_raises():
    setter = _blas._thread_setter()
    if setter is None:
        return
    before = setter(2)
    try:
        with pytest.raises(RuntimeError), _blas.threads(8):
            raise RuntimeError("inside")
        assert setter(2) == 2
    finally:
        setter(before)


@nb.njit
def _solve(blas, n, m, L, B):
    _blas.solve_lower(blas, n, m, L, B)


def test_solve_lower_applies_the_inverse_of_the_lower_triangle():
    rng = np.random.default_rng(8)
    L = rng.standard_normal((5, 5)) + 4.0 * np.eye(5)  # the upper triangle must be ignored
    B = rng.standard_normal((6, 4))  # a leading 5 x 3 block of a larger buffer
    want = B.copy()
    want[:5, :3] = np.linalg.solve(np.tril(L), B[:5, :3])
    _solve(_blas.routines(), 5, 3, L, B)
    np.testing.assert_allclose(B, want, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("bad", ["strided rows", "broadcast"])
def test_an_operand_blas_cannot_read_is_refused_when_the_kernel_compiles(bad):
    A = np.ones((4, 6))[:, ::2] if bad == "strided rows" else np.broadcast_to(np.ones(3), (4, 3))
    B, C = np.ones((3, 2)), np.zeros((4, 2))
    with pytest.raises(nb.core.errors.TypingError, match="C-contiguous"):
        _gemm(_blas.routines(), False, False, 4, 2, 3, 1.0, A, B, 0.0, C)
    assert np.all(C == 0.0)


def test_integer_scale_factors_are_taken_as_numbers():
    A, B, C = np.eye(2), np.full((2, 2), 3.0), np.ones((2, 2))
    _gemm(_blas.routines(), False, False, 2, 2, 2, 2, A, B, 1, C)
    np.testing.assert_array_equal(C, np.full((2, 2), 7.0))
