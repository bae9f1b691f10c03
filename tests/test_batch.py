"""``BatchedFunction``: the zero-copy buffer evaluation equals CasADi's ``DM`` evaluation."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from ohio_opt._batch import BatchedFunction


def _reference(f: ca.Function, n: int, columns: list[np.ndarray]) -> list[np.ndarray]:
    return [np.asarray(o.full()) for o in f.map(n, "serial").call([ca.DM(c) for c in columns])]


@pytest.mark.parametrize("n", [1, 7, 100, 70])  # 70 is padded to a bucket of 72
def test_dense_and_sparse_outputs_match_dm_evaluation(n: int) -> None:
    x, p = ca.SX.sym("x", 3), ca.SX.sym("p", 4, 2)
    y = ca.sin(x) * ca.sum1(ca.vec(p))
    f = ca.Function("f", [x, p], [y, ca.jacobian(ca.sin(x) * p[0, 1], x),
                                  ca.sparsify(ca.vertcat(x[0] * p[1, 0], 0, x[2]))])
    assert not f.sparsity_out(1).is_dense() and not f.sparsity_out(2).is_dense()
    rng = np.random.default_rng(0)
    X, P = rng.normal(size=(3, n)), rng.normal(size=(4, 2 * n))
    got = BatchedFunction(f)(X, P)
    for g, r in zip(got, _reference(f, n, [X, P]), strict=True):
        assert g.shape == r.shape
        np.testing.assert_array_equal(g, r)


def test_sparse_input_is_gathered_through_its_pattern() -> None:
    a = ca.SX.sym("a", ca.Sparsity.lower(3))  # 6 structural entries of a 3 x 3 matrix
    f = ca.Function("f", [a], [ca.mtimes(a, ca.DM([1.0, 2.0, 3.0]))])
    rng = np.random.default_rng(1)
    dense = np.tril(rng.normal(size=(3, 3)))
    batch = np.hstack([dense, 2 * dense])
    got = BatchedFunction(f)(batch)[0]
    v = np.array([1.0, 2.0, 3.0])
    np.testing.assert_allclose(got, np.column_stack([dense @ v, 2 * dense @ v]))


def test_a_failing_column_gets_nan_and_the_others_their_values() -> None:
    # x >= p with x <= 1: infeasible where p > 1; the solver's failure isolates that column.
    x, p = ca.SX.sym("x"), ca.SX.sym("p")
    solver = ca.nlpsol("s", "ipopt", {"x": x, "p": p, "f": (x - 2) ** 2, "g": x - p},
                       {"ipopt.print_level": 0, "print_time": False, "error_on_fail": True})
    ps = ca.MX.sym("ps")
    f = ca.Function("f", [ps], [solver(x0=0, p=ps, lbx=-10, ubx=1, lbg=0, ubg=ca.inf)["x"]])
    got = BatchedFunction(f)(np.array([[0.0, 0.5, 3.0, 0.2]]))[0][0]
    np.testing.assert_allclose(got[[0, 1, 3]], 1.0, atol=1e-6)
    assert np.isnan(got[2])


def test_a_long_batch_is_evaluated_in_blocks_with_the_same_values(monkeypatch) -> None:
    import ohio_opt._batch as batch

    x, p = ca.SX.sym("x", 3), ca.SX.sym("p", 4, 2)
    f = ca.Function("f", [x, p], [ca.sin(x) * ca.sum1(ca.vec(p)), ca.vertcat(x[0] * p[1, 0])])
    rng = np.random.default_rng(2)
    n = 1000
    X, P = rng.normal(size=(3, n)), rng.normal(size=(4, 2 * n))
    whole = BatchedFunction(f)(X, P)
    built: list[int] = []
    real_map = batch.BatchedFunction._map

    def spy(self, m):
        built.append(m)
        return real_map(self, m)

    monkeypatch.setattr(batch, "MAX_BLOCK_COLUMNS", 128)
    monkeypatch.setattr(batch.BatchedFunction, "_map", spy)
    blocked = BatchedFunction(f)(X, P)
    assert max(built) <= 128  # no map over more columns than a block
    for a, b in zip(blocked, whole, strict=True):
        assert a.shape == b.shape
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(blocked[0], _reference(f, n, [X, P])[0])


def test_rows_evaluates_row_major_batches_block_by_block(monkeypatch) -> None:
    import ohio_opt._batch as batch
    from ohio_opt.errors import InputError

    x, q = ca.SX.sym("x", 3), ca.SX.sym("q", 2)
    f = ca.Function("f", [x, q], [ca.vertcat(ca.sin(x) * q[0], q[1]), ca.sum1(x)])
    rng = np.random.default_rng(3)
    X, Q = rng.normal(size=(300, 3)), rng.normal(size=(300, 2))
    whole = [o.T for o in BatchedFunction(f)(X.T, Q.T)]
    monkeypatch.setattr(batch, "MAX_BLOCK_COLUMNS", 64)
    got = BatchedFunction(f).rows(X, Q)
    for g, w in zip(got, whole, strict=True):
        assert g.shape == w.shape and g.flags.c_contiguous
        np.testing.assert_array_equal(g, w)
    assert [o.shape for o in BatchedFunction(f).rows(X[:0], Q[:0])] == [(0, 4), (0, 1)]
    with pytest.raises(InputError, match="disagree"):
        BatchedFunction(f).rows(X, Q[:10])
    m = ca.SX.sym("m", 2, 2)
    with pytest.raises(InputError, match="column vectors"):
        BatchedFunction(ca.Function("g", [m], [ca.trace(m)])).rows(np.zeros((5, 4)))
