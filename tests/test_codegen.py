"""Generated C: cached by the code's hash, the same values as CasADi, and the timing program."""

import casadi as ca
import numpy as np
import pytest

from ocp import codegen

pytestmark = pytest.mark.skipif(codegen.compiler() is None, reason="no C compiler")


def _f(gain: float) -> ca.Function:
    x, y = ca.SX.sym("x", 3), ca.SX.sym("y", 2)
    return ca.Function("toy", [x, y], [gain * ca.sin(x) * y[0], ca.vertcat(ca.sumsqr(x), y[1])])


def test_compiled_once_per_code_and_equal_to_casadi():
    f = _f(2.0)
    so = codegen.compile_function(f)
    assert codegen.compile_function(f) == so  # the cached library
    assert codegen.compile_function(_f(3.0)) != so  # other constants, other code, other library
    cf = codegen.CFunction(f, so)
    x, y = np.array([0.1, -0.7, 2.0]), np.array([1.5, -3.0])
    cf.inputs[0][:], cf.inputs[1][:] = x, y
    assert cf() == 0
    ref = f(x, y)
    for out, r in zip(cf.outputs, ref):
        assert np.allclose(out, np.asarray(r).ravel(), rtol=1e-14, atol=0.0)
    ext = codegen.external(f)
    assert np.allclose(np.asarray(ext(x, y)[0]).ravel(), np.asarray(ref[0]).ravel(), rtol=1e-14, atol=0.0)


def test_timing_program_times_every_call():
    f = _f(2.0)
    x0, y0 = np.zeros(3), np.ones(2)
    t = codegen.time_in_c(f, [x0, y0], [[np.full(3, k)] for k in range(9)], carry=[(1, 1)])
    assert t.shape == (10,) and np.all(t > 0) and np.all(t < 0.1)
