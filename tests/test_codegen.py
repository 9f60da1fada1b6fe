"""Generated C: cached by the code's hash, verified before loading, the same values as CasADi, the timing
program, and the Python path when no compiler works."""

import dataclasses
import json
import os
import shutil
import stat
import subprocess
import sys

import casadi as ca
import numpy as np
import pytest

from ocp.runtime import codegen, stored

from ocp.model import steady_state
from ocp.control import driver
from ocp.control.rti.controller import Rti
from ocp.model.scenarios import phase_drop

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


def _check(f: ca.Function, so) -> None:
    """The library at ``so`` computes ``f`` (loaded here for the first time: ctypes reuses a loaded path)."""
    cf = codegen.CFunction(f, so)
    x, y = np.array([0.1, -0.7, 2.0]), np.array([1.5, -3.0])
    cf.inputs[0][:], cf.inputs[1][:] = x, y
    assert cf() == 0
    assert np.allclose(cf.outputs[0], np.asarray(f(x, y)[0]).ravel(), rtol=1e-14, atol=0.0)


def _empty_library(path):
    """A valid shared library without the function's symbols."""
    src = path.with_suffix(".c")
    src.write_text("int unrelated(void) { return 1; }\n")
    subprocess.run([codegen.compiler(), "-shared", "-fPIC", str(src), "-o", str(path)], check=True)


@pytest.mark.parametrize("damage", ["tampered", "planted", "truncated", "no symbol", "record edited"])
def test_a_damaged_or_planted_library_is_refused_before_loading_and_rebuilt(damage, tmp_path, monkeypatch, capfd):
    """A library is loaded only when its SHA-256 is the one recorded when it was built (the cache folder
    private to the user): a tampered one (other constants: silently wrong numbers), a planted one (no
    record), a truncated one (SIGBUS on loading), one without its symbol (AttributeError) and one whose
    record was edited are refused with one line naming the file, and rebuilt."""
    monkeypatch.setenv("AFE_CACHE_DIR", str(tmp_path / "cache"))
    gain = 10.0 + ["tampered", "planted", "truncated", "no symbol", "record edited"].index(damage)
    f = _f(gain)  # a library of its own per case: ctypes would reuse one loaded before by path
    so = codegen.compile_function(f)
    record = so.with_name(so.name + ".json")
    assert stat.S_IMODE((tmp_path / "cache" / "codegen").stat().st_mode) == 0o700
    assert stat.S_IMODE(so.parent.stat().st_mode) == 0o700
    if damage == "tampered":
        shutil.copy(codegen.compile_function(_f(-gain)), so)  # same symbols, other numbers
    elif damage == "planted":
        record.unlink()
    elif damage == "truncated":
        so.write_bytes(so.read_bytes()[:so.stat().st_size // 3])
    elif damage == "no symbol":
        _empty_library(so)
    else:
        record.write_text(record.read_text().replace('"sha256_of_file": "', '"sha256_of_file": "0'))
    capfd.readouterr()
    assert codegen.compile_function(f) == so
    err = capfd.readouterr().err
    assert err.count(f"{so} is not the file built there") == 1 and "rebuilding it" in err
    _check(f, so)
    assert codegen.compile_function(f) == so and capfd.readouterr().err == ""  # now sound: reused silently


def test_a_cache_folder_of_another_user_is_not_used(tmp_path, monkeypatch, capfd):
    monkeypatch.setenv("AFE_CACHE_DIR", str(tmp_path))
    (tmp_path / "codegen").mkdir()
    os.chown(tmp_path / "codegen", 4242, 4242)
    if (tmp_path / "codegen").stat().st_uid != 4242:
        pytest.skip("cannot give a folder to another user here")
    assert codegen.compile_function(_f(20.0)) is None
    err = capfd.readouterr().err
    assert err.count("\n") == 1 and "belongs to another user" in err and "using the Python path" in err


def test_a_failing_compiler_gives_the_python_path_with_one_note(tmp_path):
    """``CC=/bin/false``: ``afe simulate --controller mpc-rti`` runs on the Python path, one note, exit 0."""
    args = ["simulate", "--controller", "mpc-rti", "--profile", "phase_c:20:60:1.0", "--steps", "80", "--json",
            "--out", str(tmp_path / "out")]
    res = subprocess.run([sys.executable, "-m", "afe.cli", *args], capture_output=True, text=True, timeout=300,
                         env={**os.environ, "CC": "/bin/false", "AFE_CACHE_DIR": str(tmp_path / "cache")})
    assert res.returncode == 0, res.stderr
    assert res.stderr.startswith("note: the C compiler /bin/false failed (exit 1") and res.stderr.count("\n") == 1
    assert "using the Python path" in res.stderr
    assert json.loads(res.stdout)["v_dc_min"] > 4000.0


def test_a_cache_folder_that_cannot_be_written_gives_the_python_path_with_one_note(cfg, eta0, monkeypatch, capfd):
    """A read-only cache folder: the RTI controller and the operating point are computed, not cached, one
    note each, and the rollout is the Python path's."""
    monkeypatch.setenv("AFE_CACHE_DIR", "/proc/afe-cache")  # read-only even for root
    stored.note.cache_clear()  # each note is printed once per process
    capfd.readouterr()
    assert codegen.compile_function(_f(30.0)) is None
    c = cfg.replace(rti=dataclasses.replace(cfg.rti, u_weight=1.02 * cfg.rti.u_weight))  # not built before
    tr = driver.run(Rti(c, False), c, phase_drop(60, 10, 50, 1.0), eta0)
    assert not bool(tr["c_path"])
    steady_state._operating_point.cache_clear()
    assert np.array_equal(steady_state.operating_point(cfg), eta0)
    notes = capfd.readouterr().err.splitlines()
    assert len(notes) == 2, notes
    assert notes[0].startswith("note: cannot use the cache folder /proc/afe-cache/codegen for generated C")
    assert notes[0].endswith("using the Python path")
    assert notes[1].startswith("note: cannot write /proc/afe-cache/operating_point_")


def test_hpipm_options_get_their_defaults_before_the_generated_assignments():
    """Each HPIPM block of generated code first gets ``d_ocp_qp_ipm_arg_set_default`` of its own mode, so
    that the fields the code generator does not name are not left as the stack held them."""
    block = "  p.N = 10;\n  p.hpipm_options.mu0 = 1e1;\n  p.hpipm_options.iter_max = 30;\n  p.hpipm_options.mode = {};\n"
    code = "int f() {\n" + block.format(3) + "}\nint g() {\n" + block.format(1) + "}\n"
    out = codegen._complete_hpipm_options(code)
    assert out.count("d_ocp_qp_ipm_arg_set_default") == 2
    for mode in (3, 1):
        call = f"  d_ocp_qp_ipm_arg_set_default((enum hpipm_mode) {mode}, &p.hpipm_options);\n"
        assert call + "  p.hpipm_options.mu0 = 1e1;\n  p.hpipm_options.iter_max = 30;\n  p.hpipm_options.mode = " \
            f"{mode};" in out
    assert "".join(ln + "\n" for ln in out.splitlines() if "set_default" not in ln) == code
    assert codegen._complete_hpipm_options("int f() { return 0; }\n") == "int f() { return 0; }\n"


def test_generated_hpipm_solves_the_qp_its_plugin_solves():
    """The RTI's stage-structured QP through HPIPM: generated C returns success and the plugin's ``u`` (the QP
    re-prepared in the feedback phase, as after a grid event)."""
    from ocp.control.grid_predictor import SequenceEstimator
    from ocp.control.rti.phases import rti_functions
    from ocp.model.params import Config

    cfg = Config()
    cfg = cfg.replace(rti=dataclasses.replace(cfg.rti, qp_solver="hpipm"))
    fns = rti_functions(cfg, False)
    eta = steady_state.operating_point(cfg)
    seq = SequenceEstimator(cfg).update(np.array([cfg.drive.tau_l, 0.7 * cfg.drive.V_g, 0.0]))  # a deep sag
    d_in = fns.d_in(None, seq, 0, fresh=True)
    moved = eta.copy()
    moved[1] *= 0.98
    mem = np.asarray(fns.init(eta, d_in)).ravel()
    u_plugin, _, ok = fns.feedback(moved, d_in, mem)
    assert float(ok[0]) == 1.0
    cf = codegen.CFunction(fns.feedback, fns.compiled["rti_feedback"])
    for buf, a in zip(cf.inputs, (moved, d_in, mem)):
        buf[:] = a
    assert cf() == 0
    u_plugin = np.asarray(u_plugin).ravel()
    assert np.abs(u_plugin).max() > 1e-3
    assert np.abs(cf.outputs[0] - u_plugin).max() <= 1e-9 * max(1.0, np.abs(u_plugin).max())
