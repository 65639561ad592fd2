"""CasADi Functions called on numpy arrays through CasADi's buffer interface.

A plain call converts every argument to a ``DM`` and every result back (about 50 to 150
us per call, more than the evaluation itself for the small functions of the projection
and the relation tangent); the buffer interface reads and writes numpy memory directly
(about 15 us). Results are dense numpy arrays of the outputs' shapes.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray


class ArrayFunction:
    """A CasADi Function evaluated on numpy arrays.

    Parameters
    ----------
    fn : casadi.Function
        Any function; its outputs are densified once, here.

    Notes
    -----
    Every call makes its own buffer (about 4 us), so one ArrayFunction may be called from
    several threads at once.
    """

    def __init__(self, fn: ca.Function) -> None:
        ins = fn.sx_in() if fn.is_a("SXFunction") else fn.mx_in()
        outs = fn.call(ins)
        self.fn = ca.Function(fn.name() + "_dense", ins, [ca.densify(o) for o in outs])
        self._in = [self.fn.size_in(i) for i in range(self.fn.n_in())]
        self._out = [self.fn.size_out(i) for i in range(self.fn.n_out())]

    def __call__(self, *args: ArrayLike) -> tuple[NDArray[np.float64], ...]:
        """The outputs, each of shape (rows, cols) of the function's output (column-major
        inputs: a matrix argument is passed as the matrix)."""
        if len(args) != len(self._in):
            raise TypeError(f"{self.fn.name()}: expected {len(self._in)} arguments, got {len(args)}")
        buf, evaluate = self.fn.buffer()
        keep = []
        for i, (a, (r, c)) in enumerate(zip(args, self._in)):
            x = np.ravel(np.asarray(a, dtype=float), order="F")
            if x.size != r * c:
                raise ValueError(f"{self.fn.name()}: argument {i} has {x.size} entries, expected {r} x {c}")
            keep.append(x)
            buf.set_arg(i, memoryview(x))
        res = [np.empty(r * c) for r, c in self._out]
        for i, x in enumerate(res):
            buf.set_res(i, memoryview(x))
        evaluate()
        return tuple(x.reshape(shape, order="F") for x, shape in zip(res, self._out))
