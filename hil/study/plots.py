"""PNG analogues of the seed paper's Figures 4-11 from a ``hil paper`` run."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from hil.study.scenarios import CASE2_SEGMENTS

LABELS = {"rs": "RS (ours)", "pid": "PID (tuned)", "pid_paper": "PID (Eq. 65 gains)"}


def _pair(
    ax: Any, runs: dict[str, dict[str, Any]], x: str, y: str, *, ref: str | None = None
) -> None:
    for kind in ("pid", "rs"):
        sig = runs[kind]["signals"]
        ax.plot(sig[x], sig[y], lw=0.8, label=LABELS[kind])
    if ref:
        sig = runs["rs"]["signals"]
        ax.plot(sig[x], sig[ref], "k--", lw=0.8, label="reference")
    ax.grid(alpha=0.3)


def write_all(results: dict[str, dict[str, Any]], out_dir: str | Path, ts_s: float) -> list[Path]:
    """Write every figure whose runs are in ``results``; returns the files written."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    c1 = sorted(
        {k.split("/")[1] for k in results if k.startswith("1/") and k.split("/")[2] == str(ts_s)},
        key=float,
    )
    if c1:
        for sig, fig_no, ylabel in (
            ("pitch_deg", 4, "pitch (deg)"),
            ("u_mm", 5, "slider command (mm)"),
        ):
            fig, axes = plt.subplots(len(c1), 1, figsize=(9, 2.4 * len(c1)), sharex=True)
            axes = axes if len(c1) > 1 else [axes]
            for ax, f in zip(axes, c1, strict=True):
                runs = {k: results[f"1/{f}/{ts_s}/{k}"] for k in ("rs", "pid")}
                x = "t_fine" if sig == "pitch_deg" else "t"
                _pair(ax, runs, x, sig, ref="ref_deg" if sig == "pitch_deg" else None)
                ax.set_ylabel(ylabel)
                ax.set_title(f"Case 1, f = {f} Hz, Ts = {ts_s} s", fontsize=9)
            axes[0].legend(fontsize=7, loc="upper left")
            axes[-1].set_xlabel("time (s)")
            fig.tight_layout()
            path = out / f"fig{fig_no:02d}_case1_{'pitch' if fig_no == 4 else 'command'}.png"
            fig.savefig(path, dpi=110)
            plt.close(fig)
            written.append(path)
    if "2/rs" in results:
        runs = {"rs": results["2/rs"], "pid": results["2/pid"]}
        sig = runs["rs"]["signals"]
        fig, axes = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
        axes[0].plot(sig["t"], sig["f_est_hz"], lw=0.8, label="estimated")
        axes[1].plot(sig["t"], sig["a_est_deg"], lw=0.8, label="estimated")
        for t0, t1, f_hz, amp in CASE2_SEGMENTS:
            axes[0].hlines(f_hz, t0, t1, colors="k", linestyles="--", lw=0.8)
            axes[1].hlines(amp, t0, t1, colors="k", linestyles="--", lw=0.8)
        axes[0].set_ylabel("frequency (Hz)")
        axes[1].set_ylabel("amplitude (deg)")
        axes[1].set_xlabel("time (s)")
        axes[0].set_title("Case 2: disturbance estimates (dashed: truth)", fontsize=9)
        fig.tight_layout()
        written.append(_save(fig, out / "fig06_case2_estimates.png"))
        written.append(
            _single(
                runs,
                out / "fig07_case2_pitch.png",
                "t_fine",
                "pitch_deg",
                "pitch (deg)",
                "Case 2",
                ref="ref_deg",
            )
        )
        written.append(
            _single(
                runs, out / "fig08_case2_command.png", "t", "u_mm", "slider command (mm)", "Case 2"
            )
        )
    if "3/rs" in results:
        runs = {"rs": results["3/rs"], "pid": results["3/pid"]}
        sig = runs["rs"]["signals"]
        fig, ax = plt.subplots(figsize=(9, 2.6))
        ax.plot(sig["t_fine"], sig["dist_deg"], lw=0.6)
        ax.set_ylabel("disturbance (deg)")
        ax.set_xlabel("time (s)")
        ax.set_title("Case 3: synthetic JONSWAP sea (pitch output disturbance)", fontsize=9)
        fig.tight_layout()
        written.append(_save(fig, out / "fig09_case3_waves.png"))
        written.append(
            _single(
                runs,
                out / "fig10_case3_pitch.png",
                "t_fine",
                "pitch_deg",
                "pitch (deg)",
                "Case 3",
                ref="ref_deg",
            )
        )
        written.append(
            _single(
                runs, out / "fig11_case3_command.png", "t", "u_mm", "slider command (mm)", "Case 3"
            )
        )
    return written


def _single(
    runs: dict[str, dict[str, Any]],
    path: Path,
    x: str,
    y: str,
    ylabel: str,
    title: str,
    *,
    ref: str | None = None,
) -> Path:
    fig, ax = plt.subplots(figsize=(9, 3))
    _pair(ax, runs, x, y, ref=ref)
    ax.set_ylabel(ylabel)
    ax.set_xlabel("time (s)")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    return _save(fig, path)


def _save(fig: Any, path: Path) -> Path:
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
