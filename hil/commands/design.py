"""``hil design``: the RS design for a known tone, printed and as JSON."""

from __future__ import annotations

import argparse
import math
from typing import Any

from hil.commands.common import (
    check_output_file,
    console,
    write_json,
)
from hil.config import MAX_DELAY_SAMPLES, ConfigError, check_tone, load

#: what the exported ``t`` is: the polynomial of the running law, over the same Youla
#: denominator as ``r``, ``s`` and ``p`` (so the reference gain is one); ``t0`` the scalar
T_CONVENTION = "B(1) T(1) / P(1) = 1"


def main(args: argparse.Namespace) -> int:
    import numpy as np

    from controller.design import (
        Plant,
        PoleSpec,
        central_poles,
        delay_margin_s,
        design_rs,
        modulus_margin,
        tone_w,
    )
    from controller.hinf import closed_loop_roots, hinf_state_feedback
    from controller.poly import add, delay, is_schur_stable, mul, residual, roots
    from hil.controllers import LoopSetup, make_rs

    check_output_file(args.json, "--json")
    cfg = load(args.config)
    ts = args.ts if args.ts is not None else cfg.design.ts_s
    f = args.disturbance_hz if args.disturbance_hz is not None else cfg.design.disturbance_hz
    if cfg.design.delay_s > MAX_DELAY_SAMPLES * ts:
        raise ConfigError(
            f"design.delay_s {cfg.design.delay_s:g} s is more than {MAX_DELAY_SAMPLES} periods"
            f" of --ts {ts:g} s"
        )
    check_tone(
        f,
        ts,
        "--disturbance-hz" if args.disturbance_hz is not None else "design.disturbance_hz",
        "--ts" if args.ts is not None else "design.ts_s",
    )
    method = args.method or cfg.adaptive.method
    setup = LoopSetup(
        cfg.glider,
        ts,
        math.radians(cfg.design.theta_trim_deg),
        poles=cfg.poles,
        delay_s=cfg.design.delay_s,
        notch_rate_rad_s=cfg.design.notch_rate_rad_s,
        method=method,
        tones=cfg.adaptive.tones,
        pitch_filter=cfg.design.pitch_filter,
    )
    plant: Plant = setup.plant()
    extra: dict[str, Any] = {}
    spec = cfg.poles
    if args.poles == "hinf":
        res = hinf_state_feedback(plant)
        spec = PoleSpec(
            direct=tuple(closed_loop_roots(res)), aux_rate_rad_s=cfg.poles.aux_rate_rad_s
        )
        extra["hinf_gamma"] = res.gamma
        extra["hinf_k"] = res.k.ravel().tolist()
    p0 = central_poles(plant, spec, n_hr=len(setup.hr) - 1)
    d = design_rs(plant, p0, w_rad=tone_w(f, ts), hr=setup.hr, rho=setup.rho)
    poles = d.closed_loop_poles
    if method == "robust":
        # the design the robust scheme installs for this tone: shaped central + notch
        import dataclasses

        ctrl = make_rs(dataclasses.replace(setup, poles=spec), freq_hz=f, adaptive=False).ctrl
        # T over the same denominator as R, S, P: the law that runs (AdaptiveRS.current_rst)
        r, s, t, p = ctrl.current_rst()
        mm, dm = ctrl.margins()
        st = ctrl.status
        extra.update(
            shaping=st.shaping,
            notch_rate_rad_s=st.notch_rate_rad_s,
            notch_depth=st.notch_depth,
            notch_detune_rad=st.notch_detune_rad,
            tone_residual=st.tone_residual,
            tone_installed=bool(st.installed_tones),
            last_refusal=st.last_refusal,
        )
        d = dataclasses.replace(
            d, p=p, r=r, s=s, t=ctrl.rst.t, q_num=np.asarray(ctrl.rst.q[0]),
            q_den=np.asarray(ctrl.rst.q[1]),
        )  # fmt: skip
        # the roots of a high-degree product lose digits: P's roots are its factors'
        sh = ctrl.central.shaped
        factors = [ctrl.p0] + ([_laguerre_den(sh.pole, len(sh.coef))] if sh and sh.coef else [])
        bank = ctrl.rst.resonators
        if bank is not None:
            for w in bank[0]:
                factors.append(np.array([1.0, -2 * bank[1] * math.cos(w), bank[1] ** 2]))
        poles = np.concatenate([roots(fct) for fct in factors])
        resid = residual(plant.a, plant.b, s, r, p, plant.d)
    else:
        # the paper's law runs as S0 u = T0 r - R0 y - Q w too: with an IIR Q
        # (design.notch_rate_rad_s) A_Q != 1 and T = T0 A_Q, as R, S and P = A_Q P0
        t = mul(d.q_den, [d.t])
        mm = modulus_margin(plant, d.r, d.s, d.p, n=4096)
        dm = delay_margin_s(plant, d.r, d.s)
        resid = d.bezout_residual()
    # white sensor noise to the pitch: the design's gain sqrt(mean_w |Typ|^2) and the PID's
    # tuned on the same model (the robust shaping bounds their ratio)
    from controller.design import output_sensitivity
    from controller.pid import pid_noise_gain
    from controller.shaping import noise_gain, uniform_grid

    wn = uniform_grid(8192)
    syp_n = ctrl.syp(wn)[1] if method == "robust" else output_sensitivity(plant, d.r, d.s, d.p, wn)
    ng, ng_pid = noise_gain(syp_n), pid_noise_gain(plant)
    # DC gain r -> y of the exported polynomials; fsum: P(1) and T(1) are sums of large
    # coefficients that nearly cancel (A_Q(1) is small), and np.sum loses the digits
    ref_gain = math.fsum(plant.b) * math.fsum(t) / math.fsum(d.p)
    # do the exported float64 coefficients themselves make a stable loop? With a
    # repeated pole of high multiplicity (the Laguerre shaping) their rounding alone can
    # move a root out of the unit circle: then only the factored form is implementable
    expanded_stable = is_schur_stable(add(mul(plant.a, d.s), mul(delay(plant.d), plant.b, d.r)))
    out = {
        "ts_s": ts,
        "disturbance_hz": f,
        "theta_trim_deg": cfg.design.theta_trim_deg,
        "a": plant.a.tolist(),
        "b": plant.b.tolist(),
        "d": plant.d,
        "p": d.p.tolist(),
        "r": d.r.tolist(),
        "s": d.s.tolist(),
        "t": t.tolist(),
        "t0": d.t,
        "t_convention": T_CONVENTION,
        "reference_gain": ref_gain,
        "expanded_stable": expanded_stable,
        "disturbance_d": d.disturbance_d.tolist(),
        "closed_loop_poles": [[float(z.real), float(z.imag)] for z in poles],
        "r0": d.r0.tolist(),
        "s0": d.s0.tolist(),
        "q_num": d.q_num.tolist(),
        "q_den": d.q_den.tolist(),
        "bezout_residual": resid,
        "poles_source": args.poles,
        "method": method,
        "modulus_margin": mm,
        "max_syp_db": 20.0 * math.log10(1.0 / mm) if mm > 0 else math.inf,
        "delay_margin_s": dm,
        "delay_margin_samples": dm / ts,
        "noise_gain": ng,
        "noise_gain_pid": ng_pid,
        "noise_vs_pid": ng / ng_pid if ng_pid > 0 else math.inf,
        **extra,
    }
    np.set_printoptions(precision=6, suppress=False)
    for key in ("a", "b", "d", "p", "r", "s", "t", "disturbance_d"):
        console.print(f"{key:>14} = {out[key]}")
    console.print(f"{'|z| poles':>14} = {np.round(np.abs(poles), 4).tolist()}")
    console.print(f"{'residual':>14} = {out['bezout_residual']:.2e}  (max |A S + q^-d B R - P|)")
    console.print(
        f"{'reference':>14} = B(1) T(1) / P(1) = {ref_gain:.6g}  (T = T0 A_Q, T0 = {d.t:.6g})"
    )
    if not expanded_stable:
        console.print(
            f"{'expanded':>14} = UNSTABLE as float64: run the factored form (docs/design.md)"
        )
    console.print(
        f"{'margins':>14} = modulus {mm:.3f} (max |Syp| {out['max_syp_db']:.1f} dB),"
        f" delay {dm:.3g} s = {dm / ts:.2f} samples  ({method})"
    )
    console.print(
        f"{'sensor noise':>14} = x{ng:.3f} in the pitch (PID x{ng_pid:.3f}: ratio"
        f" {out['noise_vs_pid']:.2f})"
    )
    if args.json:
        write_json(args.json, out)
        console.print(f"wrote {args.json}")
    return 0


def _laguerre_den(pole: float, order: int) -> Any:
    from controller.shaping import laguerre

    return laguerre(pole, order)[0]
