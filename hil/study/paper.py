"""Reproduction of the seed paper's three cases, offline, with its Table 2 beside ours.

Each run is independent, so runs are spread over worker processes. A run
returns its metrics and the (decimated) signals the figures need.
"""

from __future__ import annotations

import math
import multiprocessing
import os
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from controller.design import modulus_margin
from controller.pid import PAPER_EQ65, PIDGains
from hil.controllers import Controller, LoopSetup, ScheduledRS, make_pid, make_rs
from hil.study import metrics
from hil.study.scenarios import (
    CASE1_FREQS_HZ,
    CASE2_SEGMENTS,
    T_END_S,
    T_STEP_S,
    Disturbance,
    case1,
    case2,
    case3,
    reference_rad,
    reference_segments,
)
from hil.study.sim import SimResult, simulate
from plant_sim.glider import GliderParams

#: The seed's published numbers (Table 2 and the Case 2/3 text).
PAPER_TABLE2 = {
    0.01: {"rs": (56.0, 0.06), "pid": (1115.0, 0.76)},
    0.05: {"rs": (55.0, 0.53), "pid": (783.0, 0.93)},
    0.1: {"rs": (42.0, 2.26), "pid": (645.0, 1.14)},
    1.0: {"rs": (40.0, 3.45), "pid": (930.0, 1.07)},
}
PAPER_CASE2: dict[str, Any] = {
    "rs_settling_s": 57.0,
    "pid_settling_s": 910.0,
    # per disturbance (f1 segments, f2 segments)
    "a_est": {0.05: 0.407, 0.01: 1.63},
    "rs_es_deg": {0.05: 0.26, 0.01: 0.11},
    "pid_es_deg": {0.05: 0.97, 0.01: 2.08},
}
PAPER_CASE3 = {"rs_es_deg": 0.73, "pid_es_deg": 2.42}

CASES = ("1", "2", "3")


@dataclass(frozen=True, slots=True)
class Job:
    """One closed-loop run: which case, which controller, which sampling period."""

    case: str
    kind: str  # "rs" (the paper's scheme), "robust" (the robust scheme), "pid", "pid_paper"
    ts_s: float
    freq_hz: float | None = None
    key: str = ""
    params: GliderParams = field(default_factory=GliderParams)


def _disturbance(job: Job) -> Disturbance:
    if job.case == "1":
        assert job.freq_hz is not None
        return case1(job.freq_hz)
    return case2() if job.case == "2" else case3()


def _controller(job: Job, setup: LoopSetup) -> Controller:
    if job.kind in ("rs", "robust"):
        amp = math.radians(_disturbance(job).tones[0].amp_deg) if job.case == "1" else None
        return make_rs(setup, freq_hz=job.freq_hz, adaptive=job.case != "1", amplitude_rad=amp)
    if job.kind == "pid_paper":
        return make_pid(setup, PIDGains(tf_s=max(job.ts_s, 0.5), **PAPER_EQ65))
    return make_pid(setup)


def run_job(job: Job) -> dict[str, Any]:
    """Simulate one job and reduce it to metrics plus decimated signals."""
    theta0 = float(reference_rad(np.array([0.0]))[0])
    setup = LoopSetup(
        job.params, job.ts_s, theta0, method="robust" if job.kind == "robust" else "paper"
    )
    ctrl = _controller(job, setup)
    dist = _disturbance(job)
    res = simulate(
        job.params,
        ctrl,
        ts_s=job.ts_s,
        t_end_s=T_END_S,
        reference=reference_rad,
        disturbance=dist.at,
        x0=setup.x0(),
    )
    out = summarise(res, job, ctrl)
    out["signals"] = _signals(res)
    return out


def summarise(res: SimResult, job: Job, ctrl: Controller) -> dict[str, Any]:
    """The metrics of one run (JSON-ready)."""
    err = res.pitch_fine - res.ref_fine
    tf = res.t_fine
    es_ref = [metrics.steady_error_deg(tf, err, t0_s=a, t1_s=b) for a, b in reference_segments()]
    # effort of regulation: the steady window (second half of the +17 deg segment)
    steady_k = res.t >= T_END_S - 0.5 * (T_END_S - T_STEP_S)
    steady_f = tf >= T_END_S - 0.5 * (T_END_S - T_STEP_S)
    eff = metrics.effort(res.u[steady_k], res.slider_fine[steady_f])
    # Case 2's disturbance changes again 1000 s after the step: settle before that.
    t_settle_end = CASE2_SEGMENTS[2][1] if job.case == "2" else T_END_S
    settle = metrics.settling_time_s(tf, err, t_step_s=T_STEP_S, t_end_s=t_settle_end)
    att = metrics.attenuation(
        res.dist_fine[steady_f],
        err[steady_f],
        fs_hz=1.0 / (tf[1] - tf[0]),
        tone_hz=job.freq_hz,
    )
    out: dict[str, Any] = {
        "settling_s": settle,
        "es_deg": max(es_ref),
        "es_segments_deg": es_ref,
        "u_rms_mm": eff.u_rms_mm,
        "u_peak_mm": eff.u_peak_mm,
        "slider_travel_mm": eff.travel_mm,
        "ga_db": att.ga_db,
        "da_db": att.da_db,
        "ma_db": att.ma_db,
        "slider_saturated_pct": 100.0
        * float(
            np.mean(np.abs(np.diff(res.u)) >= 0.999 * job.params.slider.speed_max_m_s * job.ts_s)
        ),
    }
    if job.case == "2":
        out["segments"] = [
            {
                "es_deg": metrics.steady_error_deg(tf, err, t0_s=t0, t1_s=t1),
                "f_est_hz": metrics.mean_over_second_half(res.t, res.f_est_hz, t0_s=t0, t1_s=t1),
                "a_est": metrics.mean_over_second_half(res.t, res.a_est_deg, t0_s=t0, t1_s=t1),
            }
            for t0, t1, _, _ in CASE2_SEGMENTS
        ]
    if isinstance(ctrl, ScheduledRS):
        r, s, p = ctrl.ctrl.current_rs()
        mm = modulus_margin(ctrl.ctrl.plant, r, s, p)
        out["modulus_margin"] = mm
        out["syp_max_db"] = -20.0 * math.log10(mm)
        out["redesigns"] = ctrl.status.redesigns
        out["refusals"] = ctrl.status.refusals
        out["last_refusal"] = ctrl.status.last_refusal
        out["tone_installed"] = ctrl.status.installed_w_rad is not None
    return out


def _signals(res: SimResult, n_max: int = 50000) -> dict[str, list[float]]:
    k = max(1, res.t_fine.size // n_max)
    return {
        "t_fine": res.t_fine[::k].tolist(),
        "pitch_deg": np.degrees(res.pitch_fine[::k]).tolist(),
        "ref_deg": np.degrees(res.ref_fine[::k]).tolist(),
        "dist_deg": np.degrees(res.dist_fine[::k]).tolist(),
        "t": res.t.tolist(),
        "u_mm": (res.u * 1e3).tolist(),
        "f_est_hz": [None if not math.isfinite(v) else v for v in res.f_est_hz],
        "a_est_deg": [None if not math.isfinite(v) else v for v in res.a_est_deg],
    }


def jobs_for(cases: tuple[str, ...], ts_s: float, params: GliderParams) -> list[Job]:
    """The runs ``hil paper`` makes. The 1 Hz row is also run at Ts = 0.1 s."""
    jobs: list[Job] = []
    if "1" in cases:
        for f in CASE1_FREQS_HZ:
            ts_list = [ts_s] + ([0.1] if f >= 1.0 and ts_s != 0.1 else [])
            for ts in ts_list:
                key = f"1/{f}/{ts}"
                jobs.append(Job("1", "rs", ts, f, key, params))
                jobs.append(Job("1", "robust", ts, f, key, params))
                jobs.append(Job("1", "pid", ts, f, key, params))
                if ts == ts_s:
                    jobs.append(Job("1", "pid_paper", ts, f, key, params))
    for c in ("2", "3"):
        if c in cases:
            jobs.append(Job(c, "rs", ts_s, None, c, params))
            jobs.append(Job(c, "robust", ts_s, None, c, params))
            jobs.append(Job(c, "pid", ts_s, None, c, params))
    return jobs


def run_all(
    cases: tuple[str, ...],
    ts_s: float,
    *,
    params: GliderParams | None = None,
    jobs: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[dict[str, Any], dict[str, dict[str, Any]]]:
    """Run every job; returns (the JSON report, raw per-job results keyed 'key/kind')."""
    todo = jobs_for(cases, ts_s, params or GliderParams())
    n_workers = max(1, min(jobs or os.cpu_count() or 1, len(todo), 4))
    results: dict[str, dict[str, Any]] = {}
    if n_workers == 1:
        for i, job in enumerate(todo):
            results[f"{job.key}/{job.kind}"] = run_job(job)
            if progress:
                progress(i + 1, len(todo))
    else:
        ctx = multiprocessing.get_context("fork")
        with ProcessPoolExecutor(max_workers=n_workers, mp_context=ctx) as pool:
            futures = [(job, pool.submit(run_job, job)) for job in todo]
            for i, (job, fut) in enumerate(futures):
                results[f"{job.key}/{job.kind}"] = fut.result()
                if progress:
                    progress(i + 1, len(todo))
    return build_report(todo, results, ts_s), results


def _strip(run: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in run.items() if k not in ("signals", "segments")}


def build_report(
    todo: list[Job], results: dict[str, dict[str, Any]], ts_s: float
) -> dict[str, Any]:
    """The JSON layout of ``hil paper --json``."""
    report: dict[str, Any] = {"ts_s": ts_s}
    c1 = sorted(
        {(j.freq_hz, j.ts_s, j.key) for j in todo if j.case == "1"}, key=lambda x: (x[0], -x[1])
    )
    if c1:
        rows = []
        for f, ts, key in c1:
            assert f is not None
            paper = PAPER_TABLE2[f]
            row: dict[str, Any] = {
                "f_hz": f,
                "ts_s": ts,
                "rs": _strip(results[f"{key}/rs"]),
                "robust": _strip(results[f"{key}/robust"]),
                "pid": _strip(results[f"{key}/pid"]),
                "paper": {
                    "rs": {"settling_s": paper["rs"][0], "es_deg": paper["rs"][1]},
                    "pid": {"settling_s": paper["pid"][0], "es_deg": paper["pid"][1]},
                },
            }
            if f"{key}/pid_paper" in results:
                row["pid_eq65"] = _strip(results[f"{key}/pid_paper"])
            rows.append(row)
        report["case1"] = rows
    if "2/rs" in results:
        rs, pid = results["2/rs"], results["2/pid"]
        segs = []
        for (t0, t1, f, a), srs, spid in zip(
            CASE2_SEGMENTS, rs["segments"], pid["segments"], strict=True
        ):
            segs.append(
                {
                    "t0_s": t0,
                    "t1_s": t1,
                    "f_true_hz": f,
                    "a_true": a,
                    "f_est_hz": srs["f_est_hz"],
                    "a_est": srs["a_est"],
                    "f_err_pct": 100.0 * abs(srs["f_est_hz"] - f) / f,
                    "a_err_pct": 100.0 * abs(srs["a_est"] - a) / a,
                    "rs": {"es_deg": srs["es_deg"]},
                    "pid": {"es_deg": spid["es_deg"]},
                    "paper": {
                        "a_est": PAPER_CASE2["a_est"][f],
                        "rs": {"es_deg": PAPER_CASE2["rs_es_deg"][f]},
                        "pid": {"es_deg": PAPER_CASE2["pid_es_deg"][f]},
                    },
                }
            )
        rob = results["2/robust"]
        for seg, srob in zip(segs, rob["segments"], strict=True):
            seg["robust"] = {"es_deg": srob["es_deg"], "f_est_hz": srob["f_est_hz"]}
        report["case2"] = {
            "segments": segs,
            "rs": _strip(rs),
            "robust": _strip(rob),
            "pid": _strip(pid),
            "paper": {
                "rs": {"settling_s": PAPER_CASE2["rs_settling_s"]},
                "pid": {"settling_s": PAPER_CASE2["pid_settling_s"]},
            },
        }
    if "3/rs" in results:
        report["case3"] = {
            "rs": _strip(results["3/rs"]),
            "robust": _strip(results["3/robust"]),
            "pid": _strip(results["3/pid"]),
            "paper": {
                "rs": {"es_deg": PAPER_CASE3["rs_es_deg"]},
                "pid": {"es_deg": PAPER_CASE3["pid_es_deg"]},
            },
            "disturbance": "synthetic JONSWAP sea (peak period 20 s, gamma 3.3, Hs 2 deg, seeded); "
            "the paper's measured waves are not public",
        }
    return report
