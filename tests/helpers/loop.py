"""The onboard loop in-process: a board on a virtual bus, the loop, a ground station."""

from __future__ import annotations

import threading
from pathlib import Path

import can

from hil.bus import unique_virtual_channel
from hil.config import load
from hil.ground.gcs import GroundStation
from hil.ground.mav import MavLink
from hil.onboard.build import build_loop
from plant_sim.board import BoardConfig, BoardCore, BoardNode


class Rig:
    """Board thread (lockstep or real time) + onboard loop + ground station on loopback."""

    def __init__(
        self,
        *,
        clock: str = "lockstep",
        period_s: float = 0.1,
        lockstep_timeout_s: float = 2.0,
        mavlink: dict[str, object] | None = None,
        noise_deg: float = 0.0,
        method: str = "robust",
        run_dir: Path | None = None,
        **supervisor: object,
    ) -> None:
        import dataclasses

        from hil.config import AdaptiveConfig

        cfg = load(None)
        self.cfg = dataclasses.replace(
            cfg,
            adaptive=AdaptiveConfig(method=method),
            loop=dataclasses.replace(cfg.loop, clock=clock, period_s=period_s),
            supervisor=dataclasses.replace(cfg.supervisor, **supervisor),  # type: ignore[arg-type]
            mavlink=dataclasses.replace(cfg.mavlink, **(mavlink or {})),  # type: ignore[arg-type]
        )
        ch = unique_virtual_channel("loop")
        self.channel = ch
        self.bb = can.Bus(interface="virtual", channel=ch)
        self.cb = can.Bus(interface="virtual", channel=ch)
        self.core = BoardCore(
            self.cfg.glider,
            BoardConfig(
                period_s=period_s, watchdog_s=max(0.5, 3 * period_s), noise_deg=noise_deg, seed=3
            ),
        )
        self.node = BoardNode(
            self.bb, self.core, clock=clock, lockstep_timeout_s=lockstep_timeout_s
        )
        self.gcs = GroundStation(MavLink("udpin:127.0.0.1:0", system_id=255, component_id=190))
        self.loop = build_loop(
            self.cfg,
            self.cb,
            mav_url=f"udpout:127.0.0.1:{self.gcs.link.local_port}",
            run_dir=run_dir,
        )
        self.done = threading.Event()
        target = self._lockstep if clock == "lockstep" else self._realtime
        self.thread = threading.Thread(target=target, daemon=True)
        self.thread.start()

    def _lockstep(self) -> None:
        while not self.done.is_set():
            self.node.step_lockstep()

    def _realtime(self) -> None:
        self.node.run(duration_s=1e9, stop=self.done.is_set)

    def close(self) -> None:
        self.done.set()
        self.node.stop_requested = True
        self.thread.join(timeout=5)
        self.loop.shutdown()
        if self.loop.ground is not None:
            self.loop.ground.link.close()
        self.gcs.close()
        self.bb.shutdown()
        self.cb.shutdown()
