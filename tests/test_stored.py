"""Stored results: keyed by the content of the code that computes them, and write failures that name the file."""

import contextlib
import errno
import json
import os
import shutil

import numpy as np
import pytest

from afe.cli import main
from ocp.optimal import bounds
from ocp.model import steady_state
from ocp.runtime import stored
from ocp.runtime.atomic import atomic_write
from ocp.model.scenarios import phase_drop


@pytest.fixture
def code_copy(tmp_path, monkeypatch):
    """A copy of the project's ``ocp`` package as the code that is hashed (:data:`ocp.runtime.stored.ROOT`)."""
    root = tmp_path / "src"
    shutil.copytree(stored.ROOT / "ocp", root / "ocp", ignore=shutil.ignore_patterns("__pycache__"))
    monkeypatch.setattr(stored, "ROOT", root)
    yield root
    stored._module_digest.cache_clear()  # the digests of the copy, whose folder goes away
    stored._module_sources.cache_clear()
    steady_state._operating_point.cache_clear()  # what was computed with them


def _edit(path):
    """A change of the model code (the DC-link leakage times 20, as in issue 23, or any other)."""
    path.write_text(path.read_text() + "\nLEAKAGE_FACTOR = 20.0\n")
    stored._module_digest.cache_clear()  # a new process: the digest is computed once per process


def test_the_code_of_a_result_is_its_module_and_every_project_module_it_imports():
    op = set(stored.module_sources(steady_state.SOURCES))
    assert {"ocp/model/steady_state.py", "ocp/model/plant.py", "ocp/model/closed_loop.py", "ocp/model/params.py"} <= op
    assert "ocp/optimal/nlp.py" not in op and "ocp/analysis/figures.py" not in op  # not what it is computed with
    bound = set(stored.module_sources(bounds.SOURCES))
    assert op | {"ocp/optimal/bounds.py", "ocp/optimal/nlp.py"} <= bound and "ocp/control/rti/qp.py" not in bound


def test_a_model_code_change_recomputes_the_operating_point_and_the_bound(cfg, code_copy, tmp_path, monkeypatch):
    monkeypatch.setenv("AFE_CACHE_DIR", str(tmp_path / "cache"))
    solved = []
    real = steady_state._solve
    monkeypatch.setattr(steady_state, "_solve", lambda c: solved.append(c) or real(c))
    fault = phase_drop(240, 40, 200, 1.0)

    def operating_point():
        steady_state._operating_point.cache_clear()  # a new process
        return steady_state.operating_point(cfg)

    eta = operating_point()
    path, key = steady_state.operating_point_path(cfg), bounds.bound_key(cfg, fault)
    assert len(solved) == 1 and path.exists()
    np.testing.assert_array_equal(operating_point(), eta)
    assert len(solved) == 1  # the same code: the cached one
    bounds._store(tmp_path / "bounds", {"name": fault.name, "key": key, "fault": {}, "status": "Solve_Succeeded",
                                        "success": True}, {})
    assert bounds._cached(tmp_path / "bounds", cfg, fault) is not None

    _edit(code_copy / "ocp" / "model" / "plant.py")
    operating_point()
    assert len(solved) == 2 and steady_state.operating_point_path(cfg) != path  # recomputed, under a new key
    assert bounds.bound_key(cfg, fault) != key and bounds._cached(tmp_path / "bounds", cfg, fault) is None
    key = bounds.bound_key(cfg, fault)
    new = steady_state.operating_point_path(cfg)
    _edit(code_copy / "ocp" / "optimal" / "nlp.py")  # the bound's code, not the operating point's
    assert bounds.bound_key(cfg, fault) != key
    operating_point()
    assert len(solved) == 2 and steady_state.operating_point_path(cfg) == new


def test_the_generated_c_is_keyed_by_the_code_that_builds_it(code_copy, tmp_path, monkeypatch):
    from ocp.runtime import codegen

    if codegen.compiler() is None:
        pytest.skip("no C compiler")
    import casadi as ca

    monkeypatch.setenv("AFE_CACHE_DIR", str(tmp_path / "cache"))
    x = ca.SX.sym("x")
    f = ca.Function("keyed", [x], [2 * x])
    so = codegen.compile_function(f)
    assert codegen.compile_function(f) == so
    _edit(code_copy / "ocp" / "runtime" / "codegen.py")
    assert codegen.compile_function(f) != so


def test_a_failed_write_names_the_file_and_leaves_no_temporary_file(tmp_path):
    target = tmp_path / "out" / "result.npz"

    def too_large(tmp):
        tmp.write_bytes(b"partial")
        raise OSError(errno.EFBIG, "File too large")  # as write(2) raises it: no file name

    for _ in range(3):  # every retry
        with pytest.raises(OSError) as exc:
            atomic_write(target, too_large)
        assert (exc.value.filename, exc.value.strerror) == (str(target), "File too large")
    assert list(target.parent.iterdir()) == []


def test_a_failed_write_in_a_command_is_one_line_naming_the_file(tmp_path, monkeypatch, capsys):
    target = tmp_path / "out" / "balanced_base.npz"

    def too_large(file, **arrays):
        with open(file, "ab") if isinstance(file, (str, os.PathLike)) else contextlib.nullcontext(file) as fh:
            fh.write(b"partial")
        raise OSError(errno.EFBIG, "File too large")

    monkeypatch.setattr(np, "savez_compressed", too_large)
    assert main(["simulate", "--profile", "balanced", "--steps", "10", "--out", str(tmp_path / "out")]) == 1
    err = capsys.readouterr().err
    assert err == f"afe simulate: error: cannot write {target}: File too large; finished results are kept\n"
    assert not [p for p in target.parent.iterdir() if p.suffix != ".png"]  # no temporary file


def test_read_errors_are_reported_as_read_errors_naming_the_file(tmp_path, capsys):
    folder = tmp_path / "record.json"
    folder.mkdir()  # a folder where a record is expected: it cannot be read
    assert stored.read_record(folder) is None
    assert capsys.readouterr().err == f"warning: {folder} is damaged (cannot read it: Is a directory); recomputing it\n"
    assert main(["simulate", "--config", str(tmp_path), "--steps", "10", "--json"]) == 2
    err = capsys.readouterr().err
    assert err == f"afe simulate: error: cannot read config file {str(tmp_path)!r}: Is a directory\n"


def test_a_record_is_read_back_only_with_its_checksum(tmp_path, capsys):
    path = tmp_path / "r.json"
    stored.write_record(path, {"x": [1.0, float("nan")], "y": {"z": 2}})
    assert stored.read_record(path, ("x",)) == {"x": [1.0, None], "y": {"z": 2}}
    text = path.read_text()
    for what, edited in {"edited": text.replace('"z": 2', '"z": 3'),
                         "planted": json.dumps({"x": [1.0, None], "y": {"z": 2}})}.items():
        path.write_text(edited)
        assert stored.read_record(path, ("x",)) is None, what
        assert f"warning: {path} is damaged" in capsys.readouterr().err, what
    path.write_text(json.dumps(json.loads(text), indent=4))  # the same content in another layout
    assert stored.read_record(path) == {"x": [1.0, None], "y": {"z": 2}}
