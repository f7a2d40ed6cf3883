"""The row-major BLAS and LAPACK wrappers equal numpy, on whole arrays and leading blocks."""

import numba as nb
import numpy as np
import pytest

from xhat import _blas


@nb.njit
def _gemm(blas, ta, tb, m, n, k, alpha, A, B, beta, C):
    _blas.gemm(blas, ta, tb, m, n, k, alpha, A, B, beta, C)


@nb.njit
def _potrf(blas, n, S, info):
    _blas.potrf(blas, n, S, info)


@nb.njit
def _inverse(blas, n, S, info):
    _blas.potrf(blas, n, S, info)
    if info[0] == 0:
        _blas.potri(blas, n, S, info)
        for i in range(n):
            for j in range(i):
                S[j, i] = S[i, j]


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


def test_cholesky_and_inverse_of_a_leading_block():
    rng = np.random.default_rng(5)
    X = rng.standard_normal((4, 4))
    S = np.zeros((6, 6))
    S[:4, :4] = X @ X.T + np.eye(4)
    info = np.ones(1, np.int32)
    L = S.copy()
    _potrf(_blas.routines(), 4, L, info)
    assert info[0] == 0
    np.testing.assert_allclose(np.tril(L[:4, :4]), np.linalg.cholesky(S[:4, :4]), rtol=1e-13)
    Si = S.copy()
    _inverse(_blas.routines(), 4, Si, info)
    np.testing.assert_allclose(Si[:4, :4], np.linalg.inv(S[:4, :4]), rtol=1e-12, atol=1e-12)
    assert np.all(Si[4:] == 0.0) and np.all(Si[:, 4:] == 0.0)


def test_a_matrix_that_is_not_positive_definite_is_reported():
    S = np.diag([1.0, 2.0, -1.0, 4.0])
    info = np.zeros(1, np.int32)
    _potrf(_blas.routines(), 4, S, info)
    assert info[0] == 3  # the leading 3 x 3 block is the first that fails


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
