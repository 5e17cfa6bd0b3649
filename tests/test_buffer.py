"""Tests of the clustering buffer (the paper's FIFO-Buffer box, Section 3.2)."""

from __future__ import annotations

import numpy as np
import pytest

from snmpc._buffer import Batch, BufferData, FIFOBuffer


def make_batch(
    t: float, n: int = 3, *, tag: float | None = None, nw=2, N=4, nu=1, nc=2, nx=3, n_failed=0
):
    """A batch whose ``w`` rows are all ``tag`` (default ``t``) so its origin is visible."""
    tag = t if tag is None else tag
    rng = np.random.default_rng(int(10 * t) + n)
    return Batch(
        t=t,
        x=np.arange(nx, dtype=float),
        w=np.full((n, nw), tag),
        u=rng.normal(size=(n, N, nu)),
        cost=rng.uniform(10, 100, size=n),
        g=rng.normal(size=(n, nc)),
        n_failed=n_failed,
    )


# --------------------------------------------------------------------------- Batch


def test_batch_converts_and_copies():
    w = [[1, 2], [3, 4]]
    u = np.zeros((2, 3, 1))
    b = Batch(t=1, x=[0, 1], w=w, u=u, cost=[1, 2], g=np.zeros((2, 0)))
    assert b.w.dtype == float and b.t == 1.0 and isinstance(b.t, float)
    assert b.n == 2 and b.g.shape == (2, 0) and b.n_failed == 0
    u[0, 0, 0] = 99.0  # the caller's array is not shared
    assert b.u[0, 0, 0] == 0.0
    with pytest.raises(ValueError):
        b.w[0, 0] = 5.0  # read-only copy


def test_batch_with_no_successful_sample():
    b = Batch(
        t=0.0,
        x=[1.0],
        w=np.zeros((0, 2)),
        u=np.zeros((0, 4, 1)),
        cost=[],
        g=np.zeros((0, 1)),
        n_failed=5,
    )
    assert b.n == 0 and b.n_failed == 5


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("x", np.zeros((2, 1)), r"Batch\.x must be 1-D"),
        ("w", np.zeros(3), r"Batch\.w must be 2-D"),
        ("u", np.zeros((3, 4)), r"Batch\.u must be 3-D .*\(3, 4\)"),
        ("cost", np.zeros((3, 1)), r"Batch\.cost must be 1-D"),
        ("g", np.zeros(3), r"Batch\.g must be 2-D"),
        ("u", np.zeros((2, 4, 1)), r"disagree.*u \(2, 4, 1\)"),
        ("cost", np.zeros(4), r"disagree.*cost \(4,\)"),
        ("g", np.zeros((1, 2)), r"disagree.*g \(1, 2\)"),
        ("w", np.zeros((3, 0)), r"Batch\.w must have nw >= 1"),
        ("u", np.zeros((3, 0, 1)), r"Batch\.u must have N >= 1"),
        ("cost", [1.0, np.nan, 2.0], r"Batch\.cost must be finite"),
        ("w", np.full((3, 2), np.inf), r"Batch\.w must be finite"),
        ("t", np.nan, r"Batch\.t must be finite"),
        ("n_failed", -1, r"n_failed must be >= 0"),
    ],
)
def test_batch_rejects_bad_fields(field, value, match):
    fields = dict(
        t=0.0,
        x=np.zeros(3),
        w=np.zeros((3, 2)),
        u=np.zeros((3, 4, 1)),
        cost=np.zeros(3),
        g=np.zeros((3, 2)),
    )
    fields[field] = value
    with pytest.raises(ValueError, match=match):
        Batch(**fields)


@pytest.mark.parametrize(("field", "value"), [("n_failed", 1.5), ("n_failed", True), ("w", "ab")])
def test_batch_rejects_wrong_types(field, value):
    fields = dict(
        t=0.0,
        x=np.zeros(3),
        w=np.zeros((3, 2)),
        u=np.zeros((3, 4, 1)),
        cost=np.zeros(3),
        g=np.zeros((3, 2)),
    )
    fields[field] = value
    with pytest.raises(TypeError, match=field):
        Batch(**fields)


# --------------------------------------------------------------------------- FIFOBuffer


def test_fifo_evicts_the_oldest():
    buf = FIFOBuffer(2)
    b0, b1, b2 = make_batch(0.0, 3), make_batch(1.0, 2), make_batch(2.0, 4)
    buf.push(b0)
    buf.push(b1)
    assert buf.batches == (b0, b1)
    buf.push(b2)
    assert buf.batches == (b1, b2)  # b0, the oldest, went
    assert buf.n_batches == 2 and len(buf) == 6
    d = buf.data()
    assert len(d) == 6
    np.testing.assert_array_equal(d.batch, [0, 0, 1, 1, 1, 1])  # 0 = oldest held (b1)
    np.testing.assert_array_equal(d.t, [1.0, 1.0, 2.0, 2.0, 2.0, 2.0])
    np.testing.assert_array_equal(d.w[:, 0], [1.0, 1.0, 2.0, 2.0, 2.0, 2.0])
    np.testing.assert_array_equal(d.u, np.concatenate([b1.u, b2.u]))
    np.testing.assert_array_equal(d.cost, np.concatenate([b1.cost, b2.cost]))
    np.testing.assert_array_equal(d.g, np.concatenate([b1.g, b2.g]))


def test_fifo_before_it_is_full_holds_what_is_available():
    buf = FIFOBuffer(3)
    assert buf.n_batches == 0 and len(buf) == 0 and buf.batches == ()
    buf.push(make_batch(0.0, 2))
    buf.push(make_batch(1.0, 5))
    assert buf.n_batches == 2 and len(buf) == 7
    np.testing.assert_array_equal(buf.data().batch, [0, 0, 1, 1, 1, 1, 1])


def test_fifo_capacity_one_keeps_only_the_last():
    buf = FIFOBuffer(1)
    for k in range(3):
        buf.push(make_batch(float(k), 2))
    assert buf.n_batches == 1
    np.testing.assert_array_equal(buf.data().t, [2.0, 2.0])


def test_fifo_empty_batch_keeps_its_number():
    buf = FIFOBuffer(3)
    buf.push(make_batch(0.0, 2))
    buf.push(make_batch(1.0, 0, n_failed=4))
    buf.push(make_batch(2.0, 1))
    assert len(buf) == 3
    np.testing.assert_array_equal(buf.data().batch, [0, 0, 2])


def test_fifo_data_refuses_an_empty_buffer():
    buf = FIFOBuffer(2)
    with pytest.raises(ValueError, match="empty"):
        buf.data()
    buf.push(make_batch(0.0, 0, n_failed=3))
    with pytest.raises(ValueError, match="every solve failed"):
        buf.data()


def test_fifo_clear():
    buf = FIFOBuffer(2)
    buf.push(make_batch(0.0))
    buf.clear()
    assert buf.n_batches == 0 and len(buf) == 0
    buf.push(make_batch(1.0, nw=5))  # dimensions may change after clear()
    assert buf.data().w.shape == (3, 5)


@pytest.mark.parametrize(
    ("dims", "name"),
    [({"nw": 3}, "nw"), ({"N": 5}, "N"), ({"nu": 2}, "nu"), ({"nc": 0}, "nc"), ({"nx": 4}, "nx")],
)
def test_fifo_refuses_a_mismatched_batch(dims, name):
    buf = FIFOBuffer(3)
    first = make_batch(0.0)
    buf.push(first)
    with pytest.raises(ValueError, match=rf"\b{name} "):
        buf.push(make_batch(1.0, **dims))
    assert buf.batches == (first,)


def test_fifo_refuses_a_non_batch():
    buf = FIFOBuffer(2)
    with pytest.raises(TypeError, match="Batch"):
        buf.push({"t": 0.0})


@pytest.mark.parametrize(("capacity", "exc"), [(0, ValueError), (-1, ValueError)])
def test_fifo_refuses_a_non_positive_capacity(capacity, exc):
    with pytest.raises(exc, match="capacity"):
        FIFOBuffer(capacity)


@pytest.mark.parametrize("capacity", [2.5, "2", True, None])
def test_fifo_refuses_a_non_integer_capacity(capacity):
    with pytest.raises(TypeError, match="capacity"):
        FIFOBuffer(capacity)


def test_fifo_accepts_numpy_integer_capacity():
    buf = FIFOBuffer(np.int64(2))
    assert buf.capacity == 2 and type(buf.capacity) is int


# --------------------------------------------------------------------------- BufferData


def test_labels_layout():
    u = np.arange(2 * 3 * 2, dtype=float).reshape(2, 3, 2)
    d = BufferData(
        w=np.zeros((2, 1)),
        u=u,
        cost=[10.0, 20.0],
        g=[[-1.0, -2.0], [-3.0, -4.0]],
        batch=[0, 0],
        t=[0.0, 0.0],
    )
    lab = d.labels()
    assert lab.shape == (2, 3 * 2 + 1 + 2)
    np.testing.assert_array_equal(lab[0], [0, 1, 2, 3, 4, 5, 10, -1, -2])
    np.testing.assert_array_equal(lab[1], [6, 7, 8, 9, 10, 11, 20, -3, -4])


def test_labels_without_constraints():
    d = BufferData(
        w=np.zeros((3, 1)),
        u=np.ones((3, 2, 1)),
        cost=[1.0, 2.0, 3.0],
        g=np.zeros((3, 0)),
        batch=[0, 0, 1],
        t=[0.0, 0.0, 1.0],
    )
    np.testing.assert_array_equal(d.labels()[:, -1], [1.0, 2.0, 3.0])
    assert d.labels().shape == (3, 3)
    assert d.batch.dtype.kind == "i"


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("batch", [0, 1], "disagree"),
        ("batch", [0, -1, 1], "batch must hold integers"),
        ("batch", [0, 0.5, 1], "batch must hold integers"),
        ("t", [0.0, np.nan, 1.0], "finite"),
        ("u", np.zeros((3, 2)), "3-D"),
    ],
)
def test_buffer_data_validation(field, value, match):
    fields = dict(
        w=np.zeros((3, 1)),
        u=np.ones((3, 2, 1)),
        cost=np.zeros(3),
        g=np.zeros((3, 0)),
        batch=[0, 0, 1],
        t=[0.0, 0.0, 1.0],
    )
    fields[field] = value
    with pytest.raises(ValueError, match=match):
        BufferData(**fields)
