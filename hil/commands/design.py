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


def main(args: argparse.Namespace) -> int:
    import numpy as np

    from controller.design import Plant, PoleSpec, central_poles, design_rs, tone_w
    from controller.hinf import closed_loop_roots, hinf_state_feedback
    from hil.controllers import LoopSetup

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
    setup = LoopSetup(
        cfg.glider,
        ts,
        math.radians(cfg.design.theta_trim_deg),
        poles=cfg.poles,
        delay_s=cfg.design.delay_s,
        notch_rate_rad_s=cfg.design.notch_rate_rad_s,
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
    p0 = central_poles(plant, spec)
    d = design_rs(plant, p0, w_rad=tone_w(f, ts), rho=setup.rho)
    poles = d.closed_loop_poles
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
        "t": [d.t],
        "disturbance_d": d.disturbance_d.tolist(),
        "closed_loop_poles": [[float(z.real), float(z.imag)] for z in poles],
        "r0": d.r0.tolist(),
        "s0": d.s0.tolist(),
        "q_num": d.q_num.tolist(),
        "q_den": d.q_den.tolist(),
        "bezout_residual": d.bezout_residual(),
        "poles_source": args.poles,
        **extra,
    }
    np.set_printoptions(precision=6, suppress=False)
    for key in ("a", "b", "d", "p", "r", "s", "t", "disturbance_d"):
        console.print(f"{key:>14} = {out[key]}")
    console.print(f"{'|z| poles':>14} = {np.round(np.abs(poles), 4).tolist()}")
    console.print(f"{'residual':>14} = {out['bezout_residual']:.2e}  (max |A S + q^-d B R - P|)")
    if args.json:
        write_json(args.json, out)
        console.print(f"wrote {args.json}")
    return 0
