"""Uncertainty sampling: the first box of the paper's Figure 1.

Every sampler draws from a :class:`numpy.random.Generator` passed in by the caller;
none touches global random state, so a seed fixes every draw.

Reading of the paper's ``sigma``. Section 4.2 writes ``nu_i in N(0, sigma)`` with "a
variance sigma = 0.2", yet says the samples deviate from the nominal values by as much
as 45-80 %. With a variance of 0.2 the standard deviation is 0.447 and 80 % would be
a 1.8-sigma event, common among 13 x 25 draws; with a standard deviation of 0.2 it is
a 4-sigma event but 45 % (2.25 sigma) is the typical largest of 13 draws. The second
reading matches "as high as 45-80 %", so ``sigma`` here is the *standard deviation*.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ._validation import as_finite_vector, check_nonnegative_real, check_positive_int

__all__ = [
    "Sampler",
    "GaussianSampler",
    "UniformSampler",
    "DataSampler",
    "FunctionSampler",
    "as_sampler",
]


# The (*args, **kwargs) signature numpydoc reads here is typing.Protocol's placeholder
# __init__: a protocol is never instantiated, so there is no parameter to document.
@runtime_checkable
class Sampler(Protocol):  # numpydoc ignore=PR01
    """Anything that draws ``n`` parameter vectors as an ``(n, nw)`` array.

    Attributes
    ----------
    nw : int
        Number of uncertain parameters in each vector.
    """

    nw: int

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """Draw ``n`` parameter vectors.

        Parameters
        ----------
        rng : numpy.random.Generator
            Source of every random number of the draw, passed in by the caller.
        n : int
            Number of vectors to draw (the paper's ``N_n`` at each update).

        Returns
        -------
        ndarray, shape (n, nw)
            One parameter vector per row.
        """
        ...


def _spread(name: str, value: object, n: int) -> float | np.ndarray:
    """A non-negative spread: a float, or one finite value per parameter."""
    if np.ndim(value) == 0:
        return check_nonnegative_real(name, value)
    arr = as_finite_vector(name, value, n)
    if np.any(arr < 0):
        raise ValueError(f"{name} must be >= 0, got {arr.tolist()}")
    return arr


def _show(value: float | np.ndarray) -> str:
    """Numbers to 10 significant digits: exact enough to tell settings apart, readable."""
    if np.ndim(value) == 0:
        return f"{float(value):.10g}"
    return "[" + ", ".join(f"{v:.10g}" for v in np.asarray(value, dtype=float)) + "]"


def check_rng(rng: object) -> np.random.Generator:
    if not isinstance(rng, np.random.Generator):
        raise TypeError(
            f"rng must be a numpy.random.Generator (np.random.default_rng(seed)), got {rng!r}"
        )
    return rng


class GaussianSampler:
    """Multiplicative Gaussian ``w_i = (1 + nu_i) w̄_i``, ``nu_i ~ N(0, sigma^2)``.

    Positivity rule: with ``positive=True`` a component whose factor ``1 + nu_i`` is
    not above ``floor`` is drawn again (rejection, i.e. a normal truncated at
    ``nu > floor - 1``) until it is; at ``sigma = 0.2`` and ``floor = 0.01`` a redraw
    happens about once in three million components. Redraws come from the same
    generator, so the result is still a function of the seed.

    Parameters
    ----------
    nominal : array_like, shape (nw,)
        Nominal values ``w̄``.
    sigma : float or array_like of shape (nw,), default 0.2
        Standard deviation of ``nu``, one for every parameter or one per parameter (see
        the module docstring for the reading).
    positive : bool, default True
        Apply the positivity rule.
    floor : float, default 0.01
        Smallest accepted factor ``1 + nu``.

    Raises
    ------
    TypeError
        If ``nominal``, ``sigma`` or ``floor`` is not numeric.
    ValueError
        If ``nominal`` is not finite or ``sigma`` or ``floor`` is negative or not
        finite.
    """

    def __init__(
        self, nominal: np.ndarray, *, sigma: float = 0.2, positive: bool = True, floor: float = 0.01
    ) -> None:
        self.nominal = as_finite_vector("nominal", nominal, np.size(nominal))
        self.nw = self.nominal.size
        self.sigma = _spread("sigma", sigma, self.nw)
        self.positive = bool(positive)
        self.floor = check_nonnegative_real("floor", floor)

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """Draw ``n`` parameter vectors.

        Parameters
        ----------
        rng : numpy.random.Generator
            Source of every random number of the draw.
        n : int
            Number of vectors to draw.

        Returns
        -------
        ndarray, shape (n, nw)
            One parameter vector per row.

        Raises
        ------
        TypeError
            If ``rng`` is not a :class:`numpy.random.Generator` or ``n`` is not an
            integer.
        ValueError
            If ``n < 1``.
        """
        rng = check_rng(rng)
        n = check_positive_int("n", n)
        factor = 1.0 + self.sigma * rng.standard_normal((n, self.nw))
        if self.positive:
            bad = factor <= self.floor
            while np.any(bad):
                sigma = (
                    self.sigma
                    if np.ndim(self.sigma) == 0
                    else np.broadcast_to(self.sigma, factor.shape)[bad]
                )
                factor[bad] = 1.0 + sigma * rng.standard_normal(int(bad.sum()))
                bad = factor <= self.floor
        return factor * self.nominal

    def __repr__(self) -> str:
        return (
            f"GaussianSampler(nominal={_show(self.nominal)}, sigma={_show(self.sigma)}, "
            f"positive={self.positive}, floor={self.floor})"
        )


class UniformSampler:
    """Independent uniform draws in the box ``[lower, upper]``.

    Parameters
    ----------
    lower, upper : array_like, shape (nw,)
        Lower and upper bounds of each parameter.

    Raises
    ------
    TypeError
        If a bound is not numeric.
    ValueError
        If the bounds are not finite, differ in length, or ``lower`` exceeds
        ``upper`` somewhere.
    """

    def __init__(self, lower: np.ndarray, upper: np.ndarray) -> None:
        self.lower = as_finite_vector("lower", lower, np.size(lower))
        self.upper = as_finite_vector("upper", upper, self.lower.size)
        bad = np.flatnonzero(self.lower > self.upper)
        if bad.size:
            j = int(bad[0])
            raise ValueError(f"lower[{j}]={self.lower[j]} is above upper[{j}]={self.upper[j]}")
        self.nw = self.lower.size

    @classmethod
    def relative(cls, nominal: np.ndarray, half_width: float | np.ndarray) -> UniformSampler:
        """Build the sampler of the box ``w̄ (1 ± half_width)``.

        Parameters
        ----------
        nominal : array_like, shape (nw,)
            Nominal values ``w̄``, the centre of the box.
        half_width : float or array_like of shape (nw,)
            Relative half-width, one for every parameter or one per parameter, in
            ``[0, 1)`` so that no draw changes a sign.

        Returns
        -------
        UniformSampler
            The sampler of that box.

        Raises
        ------
        TypeError
            If ``nominal`` or ``half_width`` is not numeric.
        ValueError
            If ``nominal`` is not finite or ``half_width`` is outside ``[0, 1)``.
        """
        w = as_finite_vector("nominal", nominal, np.size(nominal))
        hw = _spread("half_width", half_width, w.size)
        if np.any(hw >= 1):
            raise ValueError(
                f"half_width must be < 1 to keep each parameter's sign, got {_show(hw)}"
            )
        a, b = w * (1 - hw), w * (1 + hw)
        return cls(np.minimum(a, b), np.maximum(a, b))

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """Draw ``n`` parameter vectors.

        Parameters
        ----------
        rng : numpy.random.Generator
            Source of every random number of the draw.
        n : int
            Number of vectors to draw.

        Returns
        -------
        ndarray, shape (n, nw)
            One parameter vector per row.

        Raises
        ------
        TypeError
            If ``rng`` is not a :class:`numpy.random.Generator` or ``n`` is not an
            integer.
        ValueError
            If ``n < 1``.
        """
        rng = check_rng(rng)
        n = check_positive_int("n", n)
        return rng.uniform(self.lower, self.upper, size=(n, self.nw))

    def __repr__(self) -> str:
        return f"UniformSampler(lower={_show(self.lower)}, upper={_show(self.upper)})"


class DataSampler:
    """Draws rows, with replacement, from user data (e.g. parameters identified on real plants).

    Parameters
    ----------
    data : array_like, shape (n_rows, nw)
        One parameter vector per row; the sampler keeps a copy.

    Raises
    ------
    ValueError
        If ``data`` is not a non-empty 2-D array or holds a value that is not finite.
    """

    def __init__(self, data: np.ndarray) -> None:
        arr = np.asarray(data, dtype=float)
        if arr.ndim != 2 or arr.shape[0] < 1 or arr.shape[1] < 1:
            raise ValueError(f"data must be a non-empty (n_rows, nw) array, got shape {arr.shape}")
        if not np.all(np.isfinite(arr)):
            row = int(np.argwhere(~np.isfinite(arr))[0][0])
            raise ValueError(f"data row {row} is not finite: {arr[row].tolist()}")
        self.data = arr.copy()
        self.nw = arr.shape[1]

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """Draw ``n`` rows of the data, uniformly and with replacement.

        Parameters
        ----------
        rng : numpy.random.Generator
            Source of every random number of the draw.
        n : int
            Number of rows to draw.

        Returns
        -------
        ndarray, shape (n, nw)
            Copies of the drawn rows.

        Raises
        ------
        TypeError
            If ``rng`` is not a :class:`numpy.random.Generator` or ``n`` is not an
            integer.
        ValueError
            If ``n < 1``.
        """
        rng = check_rng(rng)
        n = check_positive_int("n", n)
        return self.data[rng.integers(0, self.data.shape[0], size=n)].copy()

    def __repr__(self) -> str:
        return f"DataSampler(n_rows={self.data.shape[0]}, nw={self.nw})"


class FunctionSampler:
    """A sampler made of a function ``fn(rng, n)`` that returns an ``(n, width)`` array.

    Parameters
    ----------
    fn : callable
        ``fn(rng, n)``: draws ``n`` vectors from the :class:`numpy.random.Generator`
        ``rng`` (and from nothing else, so that a seed fixes the draw).
    width : int
        Entries of each vector (``nw`` for parameters, ``nx`` for states).

    Raises
    ------
    TypeError
        If ``fn`` is not callable or ``width`` is not an integer.
    ValueError
        If ``width < 1``.
    """

    def __init__(self, fn: Callable[[np.random.Generator, int], Any], width: int) -> None:
        if not callable(fn):
            raise TypeError(f"fn must be callable, got {fn!r}")
        self.fn = fn
        self.nw = check_positive_int("width", width)

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """Draw ``n`` vectors with ``fn``.

        Parameters
        ----------
        rng : numpy.random.Generator
            Source of every random number of the draw.
        n : int
            Number of vectors to draw.

        Returns
        -------
        ndarray, shape (n, width)
            One vector per row.

        Raises
        ------
        ValueError
            If ``fn`` returns another shape or a value that is not finite.
        """
        rng = check_rng(rng)
        n = check_positive_int("n", n)
        what = f"{getattr(self.fn, '__name__', 'fn')}(rng, {n})"
        return _checked_draw(what, self.fn(rng, n), n, self.nw)

    def __repr__(self) -> str:
        name = getattr(self.fn, "__qualname__", repr(self.fn))
        return f"FunctionSampler({name}, width={self.nw})"


def _checked_draw(what: str, value: Any, n: int, width: int) -> np.ndarray:
    if value is None:
        raise TypeError(f"{what} returned None, expected an array of shape ({n}, {width})")
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{what} must return numbers, got {type(value).__name__}") from exc
    if arr.shape != (n, width):
        raise ValueError(f"{what} returned shape {arr.shape}, expected ({n}, {width})")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{what} returned a value that is not finite")
    return arr


class _Checked:
    """A sampler whose every draw is checked, with errors that name its role.

    A trial draw at construction cannot see a sampler that goes wrong later (a row
    short, a sign changed, ``None`` for some seeds); a draw checked where it is made
    names the sampler's role (``sampler``, ``plants``, ``x0``) instead of failing
    later inside a solve. Everything else (``repr``, attributes) is the sampler's own,
    so that descriptions and digests of a study do not change.
    """

    def __init__(
        self, inner: Any, width: int, role: str, positive: bool, names: tuple[str, ...]
    ) -> None:
        self.inner, self.nw, self.role = inner, width, role
        self.positive, self.names = positive, names

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        inner = self.inner
        if isinstance(inner, FunctionSampler):
            label = f"{getattr(inner.fn, '__name__', 'fn')}(rng, {n})"
        else:
            label = f"{type(inner).__name__}.sample(rng, {n})"
        try:
            W = _checked_draw(label, inner.sample(rng, n), n, self.nw)
        except (TypeError, ValueError) as exc:
            raise type(exc)(f"{self.role}: {exc}") from exc
        if self.positive:
            bad = np.argwhere(W <= 0)
            if bad.size:
                i, j = (int(v) for v in bad[0])
                what = self.names[j] if j < len(self.names) else f"column {j}"
                raise ValueError(
                    f"{self.role}: {label} drew {what}={W[i, j]:g} <= 0 (row {i}), but the "
                    "problem's parameters are positive (positive_parameters=True): narrow "
                    "the distribution, or declare signed parameters"
                )
        return W

    def __getattr__(self, name: str) -> Any:
        if name.startswith("__") or name == "inner":  # unpickling asks before inner is set
            raise AttributeError(name)
        return getattr(self.inner, name)

    def __repr__(self) -> str:
        return repr(self.inner)


def parameter_sampler(obj: Any, problem: Any, role: str) -> Sampler:
    """``obj`` as a sampler of ``problem``'s parameters: their number, signs and names
    checked at every draw, errors naming ``role`` (``"sampler"``, ``"plants"``)."""
    return as_sampler(
        obj, problem.nw, role, positive=problem.positive_parameters, names=problem.parameters
    )


def as_sampler(
    obj: Any,
    width: int,
    name: str,
    *,
    what: str = "parameters",
    positive: bool = False,
    names: tuple[str, ...] | list[str] = (),
) -> Sampler:
    """Return ``obj`` as a sampler of ``width``-vectors, checked by one trial draw.

    ``obj`` is a :class:`Sampler` or a callable ``fn(rng, n)`` (wrapped in a
    :class:`FunctionSampler`). The trial draws two vectors from a generator of its own,
    so that a sampler of the wrong width fails here, with its name, and not at the
    first control update. The sampler returned checks every later draw too: its shape
    ``(n, width)``, that its values are finite and, with ``positive``, above zero; an
    error names ``name``, the shape expected and the one drawn.

    Parameters
    ----------
    obj : Sampler or callable
        The sampler.
    width : int
        Entries each vector must have.
    name : str
        Name of the argument (its role: ``sampler``, ``plants``, ``x0``), for error
        messages.
    what : str, default "parameters"
        What the vectors are, for error messages.
    positive : bool, default False
        Refuse draws with an entry that is not positive (a problem whose
        ``positive_parameters`` is true).
    names : sequence of str, optional
        Names of the entries, for error messages.

    Returns
    -------
    Sampler
        ``obj``, wrapped so that each draw is checked; ``repr`` and attributes are
        those of ``obj``.

    Raises
    ------
    TypeError
        If ``obj`` is neither a sampler nor callable, or draws something else than
        numbers.
    ValueError
        If it draws vectors of another width, or values that are not finite.
    """
    if isinstance(obj, _Checked):  # checked before (a study passes its sampler on)
        positive = positive or obj.positive
        names = tuple(names) or obj.names
        obj = obj.inner
    if not isinstance(obj, Sampler):
        if not callable(obj) or hasattr(obj, "sample"):
            raise TypeError(
                f"{name} must be a sampler (an object with nw and sample(rng, n)) or a "
                f"function fn(rng, n), got {type(obj).__name__} {obj!r}"
            )
        obj = FunctionSampler(obj, width)
    if obj.nw != width:
        raise ValueError(f"{name} draws {obj.nw} {what}, the problem has {width}")
    checked = _Checked(obj, width, name, bool(positive), tuple(names))
    checked.sample(np.random.default_rng(0), 2)
    return checked  # type: ignore[return-value]  # a Sampler by its attributes
