"""Damaged caches and run folders (torn or edited JSON, corrupt .npz) are named in a warning and recomputed."""

import json
import re

import numpy as np
import pytest

from ocp.model.metrics import untimed

from compare.run.scenarios import family
from compare.run.suite import RunFolder, Task, run_suite
from ocp.model import steady_state
from ocp.optimal.bounds import bound_profiles, load_trajectory
from ocp.model.scenarios import phase_drop

FAULT = phase_drop(240, 40, 200, 1.0)  # the fault of tests/test_ocp_bounds.py (its NLP is built once)


def _corrupt(path, offset=100):
    data = bytearray(path.read_bytes())
    data[offset:offset + 200] = b"\0" * 200
    path.write_bytes(bytes(data))


def _replant(path):
    """Replace the .npz at ``path`` by a valid one with other numbers (a planted or edited trajectory)."""
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["eta"] = arrays["eta"] * 1.01
    np.savez_compressed(path, **arrays)


def _bounds(cfg, cache):
    rec, = bound_profiles(cfg, [FAULT], workers=1, cache=cache, progress=False)
    return rec


def test_damaged_bound_cache_entries_are_named_and_recomputed(cfg, tmp_path, capsys):
    first = _bounds(cfg, tmp_path)
    json_path = next(tmp_path.glob("*.json"))
    npz_path = next(tmp_path.glob("*.npz"))
    good = json_path.read_text()
    damages = {
        "torn": lambda: json_path.write_text(good[:len(good) // 2]),
        "incomplete": lambda: json_path.write_text(json.dumps({k: v for k, v in json.loads(good).items()
                                                               if k != "status"})),
        "corrupt npz": lambda: _corrupt(npz_path),
        # numbers edited in place: valid JSON with every key, a valid .npz
        "edited cost": lambda: json_path.write_text(re.sub(r'"replay_cost": [^,]+', '"replay_cost": 1e-12', good, 1)),
        "planted npz": lambda: _replant(npz_path),
    }
    for what, damage in damages.items():
        damage()
        capsys.readouterr()
        rec = _bounds(cfg, tmp_path)
        err = capsys.readouterr().err
        named = npz_path if "npz" in what else json_path
        assert f"warning: {json_path} is damaged" in err and str(named) in err, what
        assert rec["status"] == first["status"] and rec["replay_cost"] == pytest.approx(first["replay_cost"])
        assert load_trajectory(rec)["eta"].shape == (FAULT.steps + 1, 10), what
        assert json.loads(json_path.read_text())["status"] == first["status"]  # rewritten whole
    capsys.readouterr()
    _bounds(cfg, tmp_path)
    assert "damaged" not in capsys.readouterr().err  # a sound entry is reused silently


def test_damaged_run_folder_files_are_named_and_recomputed(cfg, tmp_path, capsys):
    sc = family(cfg, "test_first")[0]  # a scenario whose trajectory is kept
    task = Task("base", sc)
    first, = run_suite(cfg, [task], RunFolder(tmp_path, "k"), progress=False)
    folder = RunFolder(tmp_path, "k")
    good = folder.json_path(task).read_text()
    damages = {
        "torn": (lambda: folder.json_path(task).write_text(good[:-40]), folder.json_path(task)),
        "edited": (lambda: folder.json_path(task).write_text(good.replace('"v_dc_min": ', '"v_dc_min": "x", "y": ')),
                   folder.json_path(task)),
        "corrupt npz": (lambda: _corrupt(folder.traj_path(task)), folder.traj_path(task)),
        "npz removed": (lambda: folder.traj_path(task).unlink(), folder.traj_path(task)),
        "edited number": (lambda: folder.json_path(task).write_text(re.sub(r'"v_dc_min": [^,]+', '"v_dc_min": 9999',
                                                                           good)), folder.json_path(task)),
        "planted npz": (lambda: _replant(folder.traj_path(task)), folder.traj_path(task)),
    }
    for what, (damage, named) in damages.items():
        damage()
        capsys.readouterr()
        folder = RunFolder(tmp_path, "k")
        rec, = run_suite(cfg, [task], folder, progress=False)
        err = capsys.readouterr().err
        assert "is damaged" in err and str(named) in err, what
        assert untimed(rec["metrics"]) == untimed(first["metrics"]), what
        assert folder.trajectory(task)["eta"].shape == (sc.profile.steps + 1, 10)
    assert RunFolder(tmp_path, "k").done(task)


def test_damaged_operating_point_cache_is_recomputed(cfg, capsys):
    steady_state._operating_point.cache_clear()  # computed or read from the cache file, not this process
    eta = steady_state.operating_point(cfg)
    path = steady_state.operating_point_path(cfg)
    good = json.loads(path.read_text())
    damages = {"not numbers": '{"eta": [1.0, "x"]}',
               # a planted record, or one edited by hand: valid JSON, no or a wrong checksum
               "no checksum": json.dumps({"eta": [v + 1.0 for v in eta.tolist()]}),
               "edited": json.dumps({**good, "eta": [v + 1.0 for v in eta.tolist()]})}
    for what, text in damages.items():
        path.write_text(text)
        steady_state._operating_point.cache_clear()
        again = steady_state.operating_point(cfg)
        assert f"warning: {path} is damaged" in capsys.readouterr().err, what
        np.testing.assert_array_equal(again, eta)
        assert json.loads(path.read_text()) == good  # rewritten whole
