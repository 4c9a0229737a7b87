"""The adaptive RS controller: a tone estimator, a Youla-Kucera redesign and the RST law,
with guards; one class per scheme behind one protocol (:class:`AdaptiveRS`).

- :class:`PaperAdaptive` (``method = "paper"``): the seed's scheme, which reproduces its
  Table 2 (:mod:`.paper`).
- :class:`RobustAdaptive` (``method = "robust"``, the default): a shaped central loop,
  a three-tone tracker, guarded notches, a sea's shaping, and a watch of every change
  it installs for as long as it is in (:mod:`.robust`, :mod:`.watch`).

The parts, each readable alone: :mod:`.guards` (the rules and the status),
:mod:`.central` (the central loop as a frozen snapshot), :mod:`.checks` and
:mod:`.noise` (pure checks returning verdicts), :mod:`.notch`, :mod:`.detune`,
:mod:`.hold`, :mod:`.trial`, :mod:`.watch`, :mod:`.sea`, :mod:`.jobs` (background jobs on
an injected executor) and :mod:`.changes` (typed changes to the running law). docs/design.md draws
which part decides what and which thread runs it.
"""

from __future__ import annotations

from typing import Any

from numpy.typing import ArrayLike

from controller.adaptive.base import AdaptiveBase, AdaptiveRS
from controller.adaptive.central import CentralLoop, shaped_design
from controller.adaptive.changes import SetBroadband, SetQ, SetResonators
from controller.adaptive.checks import Verdict
from controller.adaptive.detune import rho_of
from controller.adaptive.guards import (
    METHODS,
    SAME_TONE_FRAC,
    AdaptiveGuards,
    AdaptiveStatus,
    same_tone,
)
from controller.adaptive.jobs import Background
from controller.adaptive.paper import PaperAdaptive
from controller.adaptive.robust import RobustAdaptive
from controller.design import Plant
from controller.rls import RLSConfig
from controller.tones import TrackerConfig

__all__ = [
    "METHODS",
    "SAME_TONE_FRAC",
    "AdaptiveBase",
    "AdaptiveGuards",
    "AdaptiveRS",
    "AdaptiveStatus",
    "Background",
    "CentralLoop",
    "PaperAdaptive",
    "RobustAdaptive",
    "SetBroadband",
    "SetQ",
    "SetResonators",
    "Verdict",
    "make_adaptive",
    "rho_of",
    "same_tone",
    "shaped_design",
]


def make_adaptive(
    plant: Plant,
    p0: ArrayLike,
    *,
    method: str = "paper",
    rls: RLSConfig | None = None,
    tracker: TrackerConfig | None = None,
    **kw: Any,
) -> PaperAdaptive | RobustAdaptive:
    """The adaptive RS of ``method`` ("paper" or "robust"); ``rls`` configures the
    paper's estimator, ``tracker`` the robust scheme's; every other keyword is the
    scheme's (:class:`AdaptiveBase`, ``fixed_w_rad``, ``fixed_amplitude``)."""
    if method not in METHODS:
        raise ValueError(f"adaptive.method must be one of {', '.join(METHODS)}")
    if method == "robust":
        return RobustAdaptive(plant, p0, tracker=tracker, **kw)
    kw.pop("intersample", None)  # the paper's scheme has no inter-sample target
    kw.pop("shaping", None)
    return PaperAdaptive(plant, p0, rls=rls, **kw)
