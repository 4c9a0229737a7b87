"""What-if replay's parts: the signals a replay keeps, the closed-loop plant that carries a
changed controller past its first differing command, and the Rerun recording of logged
and replayed signals side by side.

An open-loop what-if (the logged samples fed to a changed controller) is exact only up
to the first command that differs: after it the logged samples answer commands the
changed controller did not send. The closed-loop what-if re-simulates the plant from
that tick on with the configured hull model (:mod:`plant_sim.glider`), seeded from the
logged state there (the pitch and rate of that tick's sample, the slider's position and
speed of the last board status), twice: once on the logged commands and once on the
changed controller's. What the model does not know (the sea, the tone of the run, a
model error) is reconstructed as an output disturbance, the logged pitch less the model
run on the logged commands, and added to the changed controller's model pitch: the
what-if's pitch is ``logged + (model on its commands - model on the logged ones)``, exact
when the model is the vehicle's and the disturbance acts at the output (the board
simulator's case), an estimate otherwise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from plant_sim.glider import GliderParams, State, step
from protocols.codec import PitchState, SliderStatus

#: said with every what-if, in the output, the JSON and the recording
OPEN_LOOP_NOTE = (
    "an open-loop what-if is exact only up to the first differing command: after it the"
    " logged samples answer commands the changed controller did not send"
)
CLOSED_LOOP_NOTE = (
    "closed loop: from the first differing command the plant is re-simulated on the"
    " configured hull model, seeded from the logged state there; the logged pitch less"
    " the model on the logged commands is carried as an output disturbance"
)
#: the longest RK4 step of the re-simulation (s; the board simulator's default)
MAX_STEP_S = 0.1
#: the pitch and rate the board can report (rad, rad/s): the re-simulated sample is held
#: in them as the board's is
PITCH_LIMIT_RAD, RATE_LIMIT_RAD_S = 1.31, 0.5


@dataclass(slots=True)
class Signals:
    """What a replay keeps of each tick compared, for the recording (SI units)."""

    t_s: list[float] = field(default_factory=list)
    reference_rad: list[float] = field(default_factory=list)
    pitch_logged_rad: list[float] = field(default_factory=list)
    pitch_replayed_rad: list[float] = field(default_factory=list)
    command_logged_m: list[float] = field(default_factory=list)
    command_replayed_m: list[float] = field(default_factory=list)
    mode_logged: list[int] = field(default_factory=list)
    mode_replayed: list[int] = field(default_factory=list)

    def add(
        self,
        *,
        t_s: float,
        ref: float,
        pitch: tuple[float, float],
        u: tuple[float, float],
        mode: tuple[int, int],
    ) -> None:
        self.t_s.append(t_s)
        self.reference_rad.append(ref)
        self.pitch_logged_rad.append(pitch[0])
        self.pitch_replayed_rad.append(pitch[1])
        self.command_logged_m.append(u[0])
        self.command_replayed_m.append(u[1])
        self.mode_logged.append(mode[0])
        self.mode_replayed.append(mode[1])


class ClosedLoop:
    """The plant re-simulated past the first differing command (see the module's docstring).

    Parameters
    ----------
    params : the configured hull.
    t_s : the tick it starts at (the first differing command's).
    sample : that tick's logged sample; ``status``: the last logged board status (None:
        the slider at the trim of the sample's pitch is not known, so at rest where the
        first command put it).
    """

    def __init__(
        self,
        params: GliderParams,
        *,
        t_s: float,
        sample: PitchState,
        status: SliderStatus | None,
        command_m: float,
    ) -> None:
        pos, vel = (command_m, 0.0) if status is None else (status.pos_m, status.vel_m_s)
        if not (isinstance(pos, float | int) and isinstance(vel, float | int)) or not (
            math.isfinite(pos) and math.isfinite(vel)
        ):  # a status from a file that says nothing usable: the slider where it was sent
            pos, vel = command_m, 0.0
        x0: State = (sample.pitch_rad, sample.rate_rad_s, float(pos), float(vel))
        if not all(math.isfinite(v) for v in x0):
            raise ValueError("the logged state to start from is not finite")
        self.params = params
        self.seed = x0  #: the logged state it started from (pitch, rate, slider, speed)
        self.t_s = t_s  #: the time both models are at
        self.start_t_s = t_s
        self.x_logged: State = x0  #: the model on the logged commands
        self.x_whatif: State = x0  #: the model on the changed controller's
        self.ticks = 0  #: samples made

    def advance(self, t_s: float, *, logged_m: float, whatif_m: float) -> None:
        """Both models to ``t_s`` with the last tick's commands held (zero-order hold)."""
        dt = t_s - self.t_s
        if not (math.isfinite(dt) and dt > 0):
            return
        n = max(1, math.ceil(dt / MAX_STEP_S - 1e-9))
        self.x_logged = step(self.params, self.x_logged, logged_m, dt, substeps=n)
        self.x_whatif = step(self.params, self.x_whatif, whatif_m, dt, substeps=n)
        self.t_s = t_s

    def sample(self, logged: PitchState) -> PitchState:
        """The changed controller's sample now: the logged one moved by what its commands
        did to the model (the logged one's sequence and sample time kept)."""
        self.ticks += 1
        pitch = logged.pitch_rad + (self.x_whatif[0] - self.x_logged[0])
        rate = logged.rate_rad_s + (self.x_whatif[1] - self.x_logged[1])
        return PitchState(
            pitch_rad=min(max(pitch, -PITCH_LIMIT_RAD), PITCH_LIMIT_RAD),
            rate_rad_s=min(max(rate, -RATE_LIMIT_RAD_S), RATE_LIMIT_RAD_S),
            seq=logged.seq,
            sample_time_ms=logged.sample_time_ms,
        )

    def status(self, logged: SliderStatus) -> SliderStatus:
        """The logged board status with the changed controller's slider in it."""
        lim = self.params.slider
        s = self.x_whatif[2]
        return replace(
            logged,
            pos_m=min(max(s, -0.065), 0.065),
            vel_m_s=min(max(self.x_whatif[3], -0.02), 0.02),
            at_min=s <= lim.travel_min_m + 1e-9,
            at_max=s >= lim.travel_max_m - 1e-9,
        )


def rms_error_deg(signals: Signals, *, replayed: bool, from_index: int) -> float | None:
    """RMS of pitch less reference (deg) from ``from_index`` on; None with no sample."""
    pitch = signals.pitch_replayed_rad if replayed else signals.pitch_logged_rad
    e = np.asarray(pitch[from_index:]) - np.asarray(signals.reference_rad[from_index:])
    e = e[np.isfinite(e)]
    return None if e.size == 0 else math.degrees(float(np.sqrt(np.mean(e * e))))


def blueprint() -> rrb.Blueprint:
    """Pitch, command and mode, logged beside replayed, on the loop's time."""
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.TimeSeriesView(origin="/pitch", name="pitch (deg): logged, replayed, reference"),
            rrb.TimeSeriesView(origin="/command", name="slider command (mm): logged, replayed"),
            rrb.TimeSeriesView(origin="/mode", name="mode: logged, replayed"),
            rrb.TextLogView(origin="/whatif", name="what-if"),
            row_shares=[3, 3, 1, 1],
        ),
        collapse_panels=True,
    )


def write_recording(path: str | Path, signals: Signals, notes: list[str]) -> None:
    """One Rerun recording (an .rrd file) of ``signals``, logged and replayed side by side
    on the ``sim_time`` timeline, and ``notes`` as text at the start (columns: a few
    chunks, however long the run)."""
    rec = rr.RecordingStream("petrel_hil_replay")
    rec.save(str(path), default_blueprint=blueprint())
    styles = {
        "/pitch/logged": ("logged", [90, 90, 90]),
        "/pitch/replayed": ("replayed", [220, 60, 40]),
        "/pitch/reference": ("reference", [40, 120, 220]),
        "/command/logged": ("logged", [90, 90, 90]),
        "/command/replayed": ("replayed", [220, 60, 40]),
        "/mode/logged": ("logged", [90, 90, 90]),
        "/mode/replayed": ("replayed", [220, 60, 40]),
    }
    for entity, (name, color) in styles.items():
        rec.log(entity, rr.SeriesLines(names=name, colors=[color]), static=True)
    columns: dict[str, Any] = {
        "/pitch/logged": np.degrees(signals.pitch_logged_rad),
        "/pitch/replayed": np.degrees(signals.pitch_replayed_rad),
        "/pitch/reference": np.degrees(signals.reference_rad),
        "/command/logged": 1e3 * np.asarray(signals.command_logged_m),
        "/command/replayed": 1e3 * np.asarray(signals.command_replayed_m),
        "/mode/logged": np.asarray(signals.mode_logged, dtype=float),
        "/mode/replayed": np.asarray(signals.mode_replayed, dtype=float),
    }
    times = rr.TimeColumn("sim_time", duration=np.asarray(signals.t_s, dtype=float))
    for entity, values in columns.items():
        rec.send_columns(entity, indexes=[times], columns=rr.Scalars.columns(scalars=values))
    t0 = signals.t_s[0] if signals.t_s else 0.0
    rec.set_time("sim_time", duration=t0)
    for text in notes:
        rec.log("/whatif", rr.TextLog(text, level="INFO"))
    rec.flush()
    rec.disconnect()
