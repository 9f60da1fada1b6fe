"""OCP bounds (ocp.optimal.nlp, ocp.optimal.bounds): optimality at rest, replay gap, failures, Dask, cache, resume."""

import json

import numpy as np
import pytest

from ocp.optimal import bounds
from ocp.optimal.bounds import bound_key, bound_profiles, load_trajectory
from ocp.model.closed_loop import simulate
from ocp.model.metrics import trajectory_metrics
from ocp.optimal.nlp import build_nlp
from ocp.model.params import Config, LossParams, OcpParams
from ocp.model.scenarios import Fault, Profile, balanced, disturbance, phase_drop

STEPS = 240
FAULT = phase_drop(STEPS, 40, 200, 1.0)


@pytest.fixture(scope="module")
def closed_loop_cfg():
    return Config(ocp=OcpParams(formulation="closed_loop"))


@pytest.mark.parametrize("formulation", ["plant", "closed_loop"])
def test_no_fault_optimum_is_base(formulation, eta0):
    cfg = Config(ocp=OcpParams(formulation=formulation))
    prof = balanced(STEPS)
    d = disturbance(prof, cfg.drive)
    sol = build_nlp(cfg, STEPS).solve(eta0, d)
    base = trajectory_metrics(simulate(cfg, eta0, d), cfg)["cost"]
    replay = trajectory_metrics(simulate(cfg, eta0, d, sol.u), cfg)["cost"]
    assert sol.success, sol.status
    # the loss is flat near the optimum (~1e-12), so u is zero to Ipopt's tolerance: 1e-3 is 5 V of converter
    # voltage; the last steps barely affect the loss and drift more
    assert np.abs(sol.u[:-20]).max() < 1e-3
    assert np.abs(sol.u).max() < 1e-2
    assert replay == pytest.approx(base, abs=1e-10)


def test_plant_bound_replays_exactly(cfg, eta0, tmp_path):
    rec, = bound_profiles(cfg, [FAULT], workers=1, cache=tmp_path, progress=False)
    assert rec["success"], rec["status"]
    assert rec["replay_cost"] < 1e-3 * rec["base_cost"]
    assert abs(rec["smoothing_gap"]) < 1e-8  # exact formulation: Ipopt tolerance only
    assert rec["replay_max_dv_dc"] < 1.0
    traj = load_trajectory(rec)
    assert traj["eta"].shape == (STEPS + 1, 10) and traj["u"].shape == (STEPS, 2)


def test_closed_loop_replay_within_smoothing_gap(closed_loop_cfg, tmp_path):
    rec, = bound_profiles(closed_loop_cfg, [FAULT], workers=1, cache=tmp_path, progress=False)
    assert rec["success"], rec["status"]
    # documented gap for smoothing 1e-4: well below 1e-6 per unit of loss, against a base cost of ~20
    assert abs(rec["smoothing_gap"]) < 1e-6
    assert rec["replay_cost"] < 1e-4 * rec["base_cost"]
    assert rec["u_max_abs"] <= closed_loop_cfg.ocp.u_max + 1e-9


@pytest.mark.parametrize("formulation", ["plant", "closed_loop"])
def test_forced_failure_is_recorded_with_its_retry(formulation, tmp_path):
    cfg = Config(ocp=OcpParams(max_iter=1, formulation=formulation))
    rec, = bound_profiles(cfg, [FAULT], workers=1, cache=tmp_path, progress=False)
    assert not rec["success"]
    assert rec["status"] == "Maximum_Iterations_Exceeded"
    # from the last iterate, then from the base rollout, with 4 iterations each: still too few
    assert [r["from"] for r in rec["retries"]] == ["the last iterate", "the base rollout"]
    for retry in rec["retries"]:
        assert retry["max_iter"] == 4 * cfg.ocp.max_iter and retry["window"] == [0, STEPS]
        assert retry["status"] == "Maximum_Iterations_Exceeded"
    assert json.loads((tmp_path / f"{FAULT.name}-{rec['key']}.json").read_text())["status"] == rec["status"]


def test_failed_window_retry_succeeds(tmp_path):
    # 8 iterations do not solve this fault (17 needed), the retry's 32 do: the record says both
    cfg = Config(ocp=OcpParams(max_iter=8))
    rec, = bound_profiles(cfg, [FAULT], workers=1, cache=tmp_path, progress=False)
    assert rec["success"], rec["status"]
    retry, = rec["retries"]
    assert retry["previous_status"] == "Maximum_Iterations_Exceeded" and retry["status"] == "Solve_Succeeded"


def test_resume_retries_only_failures(cfg, tmp_path, monkeypatch):
    profiles = [FAULT, phase_drop(STEPS, 60, 180, 0.5)]
    bound_profiles(cfg, profiles[1:], workers=1, cache=tmp_path, progress=False)
    real = bounds.build_nlp
    with monkeypatch.context() as m:  # an Ipopt failure (iteration limit 1, retries included) on the first
        m.setattr(bounds, "build_nlp", lambda c, n, **kw: real(c, n, **{**kw, "max_iter": 1}))
        failed, = bound_profiles(cfg, profiles[:1], workers=1, cache=tmp_path, progress=False)
    assert not failed["success"] and failed["retries"]
    calls = _count_solves(monkeypatch)
    recs = bound_profiles(cfg, profiles, workers=1, cache=tmp_path, progress=False)
    assert calls == [] and not recs[0]["success"]  # without resume: the cached failure is reported
    recs = bound_profiles(cfg, profiles, workers=1, cache=tmp_path, progress=False, retry_failed=True)
    assert calls == [FAULT.name]  # the success is reused
    assert recs[0]["success"] and recs[1]["success"]


def test_bound_beaten_by_a_planted_u_is_resolved(cfg, tmp_path):
    # a poor bound (3 Ipopt iterations per try) and a controller whose u is the optimum; re-solved with cfg
    poor_cfg = Config(ocp=OcpParams(max_iter=3))
    poor, = bound_profiles(poor_cfg, [FAULT], workers=1, cache=tmp_path, progress=False)
    good = load_trajectory(bound_profiles(cfg, [FAULT], workers=1, cache=tmp_path, progress=False)[0])
    d = disturbance(FAULT, cfg.drive)
    planted = simulate(cfg, good["eta"][0], d, good["u"])
    planted_cost = trajectory_metrics(planted, cfg)["cost"]
    assert planted_cost < poor["replay_cost"]
    runs = {"planted": (planted_cost, lambda: planted), "base": (poor["base_cost"], lambda: None)}
    rec, arrays = bounds.check_bound(cfg, FAULT, poor, runs)
    check = rec["check"]
    assert check["beaten_by"] == ["planted"] and check["resolved_from"] == "planted"
    assert check["first"]["status"] == poor["status"] and check["kept"] == "resolved"
    assert rec["start"] == "planted" and rec["replay_cost"] == check["resolved"]["replay_cost"]
    # warm-started at it: as low to Ipopt's tolerance (these costs are ~1e-11 against the base's ~20)
    assert rec["replay_cost"] <= planted_cost + 1e-10
    assert arrays is not None and arrays["u"].shape == (STEPS, 2)
    # a bound that no controller beats is left as it is
    same, none = bounds.check_bound(cfg, FAULT, rec, {"base": (poor["base_cost"], lambda: None)})
    assert same["check"]["beaten_by"] == [] and none is None


def test_dask_local_cluster_matches_local(cfg, tmp_path):
    distributed = pytest.importorskip("distributed")
    profiles = [FAULT, phase_drop(STEPS, 60, 180, 0.5)]
    local = bound_profiles(cfg, profiles, workers=1, cache=tmp_path / "local", progress=False)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster, distributed.Client(cluster) as client:
        remote = bound_profiles(cfg, profiles, scheduler=client, cache=tmp_path / "dask", progress=False)
    for a, b in zip(local, remote):
        assert a["key"] == b["key"] and a["status"] == b["status"]
        assert b["replay_cost"] == pytest.approx(a["replay_cost"], rel=1e-9, abs=1e-14)
        np.testing.assert_allclose(load_trajectory(b)["u"], load_trajectory(a)["u"], rtol=1e-9, atol=1e-12)


def _count_solves(monkeypatch):
    calls = []
    real = bounds.solve_bound

    def counting(cfg, profile):
        calls.append(profile.name)
        return real(cfg, profile)

    monkeypatch.setattr(bounds, "solve_bound", counting)
    return calls


def test_cache_invalidated_by_parameter_change(cfg, tmp_path, monkeypatch):
    calls = _count_solves(monkeypatch)
    bound_profiles(cfg, [FAULT], workers=1, cache=tmp_path, progress=False)
    bound_profiles(cfg, [FAULT], workers=1, cache=tmp_path, progress=False)
    assert calls == [FAULT.name]
    changed = cfg.replace(loss=LossParams(alpha_v=2e4))
    assert bound_key(changed, FAULT) != bound_key(cfg, FAULT)
    bound_profiles(changed, [FAULT], workers=1, cache=tmp_path, progress=False)
    assert calls == [FAULT.name, FAULT.name]


def test_resume_solves_only_missing(cfg, tmp_path, monkeypatch):
    profiles = [FAULT, phase_drop(STEPS, 60, 180, 0.5)]
    bound_profiles(cfg, profiles[:1], workers=1, cache=tmp_path, progress=False)  # the part a killed run finished
    (tmp_path / ".junk.tmp").write_text("{")  # a torn temporary file is ignored
    calls = _count_solves(monkeypatch)
    recs = bound_profiles(cfg, profiles, workers=1, cache=tmp_path, progress=False)
    assert calls == [profiles[1].name]
    assert [r["name"] for r in recs] == [p.name for p in profiles]


@pytest.mark.slow  # the largest test of the default run; test_full_test_profile_bound (slow) checks the same
def test_replay_tracks_nlp_long_after_the_fault(cfg, tmp_path):
    # one plant-only window over this horizon drifts by 1000 V after the fault cleared; chained windows
    # solved from the replay's state keep the replay on the NLP's trajectory
    prof = phase_drop(1500, 100, 400, 1.0)
    rec, = bound_profiles(cfg, [prof], workers=1, cache=tmp_path, progress=False)
    traj = load_trajectory(rec)
    assert rec["success"], rec["status"]
    assert len(rec["windows"]) > 1
    assert np.abs(traj["eta"][:, 1] - traj["eta_nlp"][:, 1]).max() < 2.0  # volts
    assert rec["replay_cost"] == pytest.approx(rec["nlp_cost"], rel=1e-3, abs=1e-9)
    assert rec["replay_cost"] < 1e-6 * rec["base_cost"]


def test_fault_windows_cover_the_horizon_from_before_the_first_fault(cfg):
    o = cfg.ocp
    prof = Profile(6000, (Fault(1300, 1900, 1.0), Fault(4000, 5600, 0.6)))
    w = bounds.fault_windows(cfg, prof)
    # u = 0 up to ocp.lead steps before the first fault, then every step is in exactly one window
    assert w[0][0] == 1300 - o.lead and w[-1][1] == 6000
    assert all(a[1] == b[0] for a, b in zip(w, w[1:]))
    assert max(hi - lo for lo, hi in w) <= o.window
    # a fault closer to step 0 than ocp.lead: from step 0
    assert bounds.fault_windows(cfg, phase_drop(2000, 300, 1560, 1.0))[0][0] == 0
    assert bounds.fault_windows(cfg, balanced(2000)) == [(0, 2000)]


@pytest.mark.slow
def test_full_test_profile_bound(cfg, tmp_path):
    """The paper's whole test profile (two faults, 10 000 steps): the bound holds the band throughout.

    Stated tolerance of the replay against the NLP trajectory: 2 V in v_dc, 2 A in i_g, and the
    replayed cost equal to the NLP's to 1e-8 (absolute; both are ~1e-9 against the base's 0.75).
    """
    from ocp.model.scenarios import test_profile

    rec, = bound_profiles(cfg, [test_profile(cfg)], workers=1, cache=tmp_path, progress=False)
    assert rec["success"], rec["status"]
    assert rec["metrics"]["v_dc_min"] >= cfg.drive.v_min
    assert rec["replay_cost"] <= 0.0037  # the shipped rPB's cost on this profile
    traj = load_trajectory(rec)
    assert np.abs(traj["eta"][:, 1] - traj["eta_nlp"][:, 1]).max() < 2.0
    assert np.abs(traj["eta"][:, 2:4] - traj["eta_nlp"][:, 2:4]).max() < 2.0
    assert rec["replay_cost"] == pytest.approx(rec["nlp_cost"], abs=1e-8)


def test_one_configuration_per_profile_must_match_the_profiles(cfg, tmp_path):
    from ocp.model.scenarios import phase_drop

    with pytest.raises(ValueError, match="configs has 1 entries for 2 profiles"):
        bounds.bound_profiles(cfg, [phase_drop(100, 10, 50, 1.0)] * 2, configs=[cfg], cache=tmp_path, progress=False)
