"""Each paper claim of the report holds on evidence made to satisfy it and flips when its input flips."""

from __future__ import annotations

import dataclasses

import pytest

from compare.report.claims import CLAIMS, Evidence, check
from compare.report.never_worse import Worst
from ocp.model.params import Config
from ocp.model import scenarios

CFG = Config()
P = CFG.drive
_PEAKS = {f"i_{ax}_peak_{f}": a for ax in "ab" for f, a in ((50, 1000.0), (150, 10.0), (250, 8.0),
                                                             (550, 2.0), (650, 2.0))}


def holding() -> Evidence:
    """Evidence on which every claim holds (figures near those of the shipped report)."""
    return Evidence(
        CFG, scenarios.test_profile(CFG), [],
        base_f1={"v_dc_min": 4708.0, "time_below_v_low": 0.376, "longest_violation": 0.62,
                 "time_outside_band": 0.75, "speed_drop_pct": 0.134},
        base_f2={"v_dc_min": 4822.0, "time_outside_band": 0.131},
        rpb_f1={"speed_drop_pct": 0.135},
        rpb_f2={"v_dc_min": 4890.0},
        rpb_full={"v_dc_min": 4880.0, "i_g_max": 1.02 * P.i_max, "time_above_i_max": 0.05,
                  "longest_above_i_max": 0.005},
        between={"residual_v_dc": 0.1, "residual_i_g": 0.1, "residual_v_dc_peak": 40.0},
        spectrum_base=dict(_PEAKS),
        spectrum_rpb={**_PEAKS, "i_b_peak_550": 5.0, "i_b_peak_650": 6.0},
        onset_mg=(P.m_max, 0.6, 0.5, 0.55),
        realtime={"controller": "mpc-rti", "p95": 2.6e-4, "median": 1.2e-4, "v_dc_min": 4948.0, "time_above_i_max": 0.002,
                  "rpb_v_dc_min": 4851.0, "path": "generated C", "sane": True,
                  "sanity": {"runs": 168, "failed": [], "fallback_steps": 0, "below_base_or_band": []}},
        gap={"scenario": "test", "paper": "rpb", "cost": {"pi-tuned": 0.5, "rpb": 0.9}, "v_dc_min": {"pi-tuned": 0.3, "rpb": 0.6}},
        bounds={"n": 118, "resolved": ["test_first"], "beaten": [], "failed": []},
        never_worse={"rpb": {"n": 167, "worse_on": [], "worst": {"v_dc_min": Worst(-1.0, "test", 4708.0, False)}}},
    )


#: a plug-in worse than the base controller on one scenario
WORSE = {"n": 167, "worse_on": ["phase_a_1.00_s0"], "worst": {"v_dc_min": Worst(12.0, "phase_a_1.00_s0", 4700.0, True)}}


#: (words of the claim, evidence field, key or tuple index, value that breaks it)
FLIPS = [
    ("never goes below 0.975 v_ref", "rpb_full", "v_dc_min", P.v_min - 1.0),
    ("goes below 4800 V", "base_f1", "time_below_v_low", 0.0),
    ("violated for more than 300 ms", "base_f1", "longest_violation", 0.29),
    ("mostly keeps v_dc within the band", "base_f2", "time_outside_band", 0.3),
    ("closer to its nominal value", "rpb_f2", "v_dc_min", 4800.0),
    ("converge to the same one", "between", "residual_v_dc", 1e-3 * P.v_ref + 0.1),
    ("converge to the same one", "between", "residual_i_g", 1e-3 * P.i_max + 0.1),
    ("brief, minor peaks", "rpb_full", "longest_above_i_max", 0.021),
    ("brief, minor peaks", "rpb_full", "i_g_max", 1.06 * P.i_max),
    ("150 Hz and 250 Hz harmonics", "spectrum_rpb", "i_a_peak_150", 1.6 * _PEAKS["i_a_peak_150"]),
    ("150 Hz and 250 Hz harmonics", "spectrum_rpb", "i_b_peak_250", 0.6 * _PEAKS["i_b_peak_250"]),
    ("peaks appear at 550 Hz and 650 Hz", "spectrum_rpb", "i_b_peak_550", 1.0),
    ("peaks appear at 550 Hz and 650 Hz", "spectrum_rpb", "i_b_peak_650", 120.0),
    ("speed drops by at most about 0.1 %", "rpb_f1", "speed_drop_pct", 0.16),
    ("speed drops by at most about 0.1 %", "rpb_f1", "speed_drop_pct", 0.115),
    ("reaches its limit with rPB", "onset_mg", 0, 0.99 * P.m_max),
    ("reaches its limit with rPB", "onset_mg", 1, P.m_max),
    ("reaches its limit with rPB", "onset_mg", 2, 0.6),
    ("computationally impractical", "realtime", "p95", 0.9 * P.h),
    ("closes less of the gap", "gap", "v_dc_min", {"pi-tuned": 0.7, "rpb": 0.6}),
    ("closes less of the gap", "gap", "cost", {"pi-tuned": 0.95, "rpb": 0.9}),
    ("at or below every controller", "bounds", "beaten", [("heldout_003", "rpb", 1e-6, 2e-6)]),
    ("never makes the drive worse", "never_worse", "rpb", WORSE),
]


def _claim(words: str) -> int:
    (k,) = [i for i, c in enumerate(CLAIMS) if words in c.claim]
    return k


def _set(ev: Evidence, field: str, key: str | int, value: float | dict) -> Evidence:
    old = getattr(ev, field)
    new = tuple(value if i == key else v for i, v in enumerate(old)) if isinstance(old, tuple) \
        else {**old, key: value}
    return dataclasses.replace(ev, **{field: new})


def test_an_nmpc_within_the_period_counts_as_practical_only_when_sane_everywhere() -> None:
    """p95 below h and v_dc min above rPB's on test_first, but a fallback elsewhere: still impractical."""
    k = _claim("computationally impractical")
    fast = _set(holding(), "realtime", "p95", 0.9 * P.h)
    assert check(fast)[k].verdict == "does not hold"
    insane = _set(fast, "realtime", "sane", False)
    insane = _set(insane, "realtime", "sanity", {"runs": 168, "failed": ["partial_load_0.30_1.00"],
                                                 "fallback_steps": 833, "below_base_or_band": ["symmetric_0.80"]})
    c = check(insane)[k]
    assert c.verdict == "holds" and "833 fallback steps" in c.measured and "1 failed" in c.measured


def test_every_claim_holds_on_the_holding_evidence_and_has_a_flip() -> None:
    assert [c.verdict for c in check(holding())] == ["holds"] * len(CLAIMS)
    assert {_claim(words) for words, *_ in FLIPS} == set(range(len(CLAIMS)))


@pytest.mark.parametrize("words, field, key, value", FLIPS)
def test_a_claim_flips_with_its_input_and_only_it(words: str, field: str, key: str | int,
                                                  value: float | dict) -> None:
    k = _claim(words)
    verdicts = [c.verdict for c in check(_set(holding(), field, key, value))]
    assert verdicts[k] == "does not hold"
    # the others read other evidence or other figures of it: they still hold
    assert [v for i, v in enumerate(verdicts) if i != k] == ["holds"] * (len(CLAIMS) - 1)


@pytest.mark.parametrize("field", ["rpb_full", "base_f1", "between", "spectrum_rpb", "onset_mg", "realtime",
                                   "gap", "never_worse"])
def test_a_claim_without_its_evidence_is_not_measured(field: str) -> None:
    claims = check(dataclasses.replace(holding(), **{field: None}))
    for c, d in zip(claims, CLAIMS):
        assert (c.verdict == "not measured") == (field in d.needs), d.claim
        assert (c.measured == "-") == (field in d.needs)


def _timed_records(**nmpc_times: float) -> list[dict]:
    """Synthetic records of test_first (base, rPB, the real-time NMPC with ``nmpc_times``) and one more
    scenario where the NMPC is sane."""
    from compare.report.claims import paper_controller
    from compare.run.controllers import realtime_nmpc
    from compare.run.scenarios import REALTIME_SCENARIO
    from compare.run.controllers import reference

    ok = {"v_dc_min": 4950.0, "time_above_i_max": 0.0, "solver_failures": 0}
    return [{"controller": c, "scenario": s, "metrics": {**ok, **(nmpc_times if c == realtime_nmpc() else {})}}
            for s in (REALTIME_SCENARIO, "symmetric_0.80")
            for c in (reference().name, paper_controller(), realtime_nmpc())]


def test_the_realtime_claim_reads_the_c_timing_program_not_the_suites_timing() -> None:
    """The suite's ctypes p95 is above h (noise of the other worker), the C program's below: the program's counts."""
    from compare.report.claims import _realtime

    suite = {"step_time_c_p95": 1.5 * P.h, "step_time_c_median": 1.2 * P.h}
    program = {"step_time_c_program_p95": 0.6 * P.h, "step_time_c_program_median": 0.4 * P.h}
    rt = _realtime(_timed_records(**suite, **program), CFG)
    assert (rt["p95"], rt["median"]) == (0.6 * P.h, 0.4 * P.h) and "program" in rt["path"] and rt["sane"]
    k = _claim("computationally impractical")
    assert check(dataclasses.replace(holding(), realtime=rt))[k].verdict == "does not hold"
    # without the program's figure (no compiler, older records) the suite's is read and said to be
    rt = _realtime(_timed_records(**suite), CFG)
    assert rt["p95"] == 1.5 * P.h and "ctypes" in rt["path"]
    assert check(dataclasses.replace(holding(), realtime=rt))[k].verdict == "holds"


def test_the_suite_asks_for_the_c_program_timing_of_the_realtime_nmpc_on_its_scenario_only() -> None:
    from compare.report.claims import paper_controller
    from compare.run.controllers import realtime_nmpc
    from compare.run.scenarios import REALTIME_SCENARIO
    from compare.run.scenarios import family
    from compare.run.suite import Task, _task_options

    first, other = family(CFG, REALTIME_SCENARIO)[0], family(CFG, "symmetric")[0]
    assert _task_options(Task(realtime_nmpc(), first), {"path": "c"}) == {"path": "c", "time_program": True}
    assert _task_options(Task(realtime_nmpc(), other), {"path": "c"}) == {"path": "c"}
    assert _task_options(Task(paper_controller(), first), None) is None
