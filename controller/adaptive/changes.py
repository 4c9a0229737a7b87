"""Typed changes to the running RST law: what a scheme decides, as values.

A scheme that learns after the command stages its changes; they are applied at the
next sample, between its observation and its command (:meth:`Staged.apply_all`), where
every change always lands.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from controller.rst import YoulaRST


@dataclass(frozen=True, slots=True)
class SetQ:
    """A new Youla parameter ``B_Q / A_Q`` (the paper's FIR or IIR notch; ``(0,)``: none)."""

    bq: tuple[float, ...]
    aq: tuple[float, ...] = (1.0,)

    def apply(self, rst: YoulaRST) -> None:
        rst.set_q(self.bq, self.aq)


@dataclass(frozen=True, slots=True)
class SetResonators:
    """The tone part of Q as a resonator bank (``ws = ()``: none)."""

    ws: tuple[float, ...]
    rho: float
    c: tuple[float, ...]
    fixed: tuple[float, ...]

    def apply(self, rst: YoulaRST) -> None:
        rst.set_resonators(self.ws, self.rho, self.c, self.fixed)


@dataclass(frozen=True, slots=True)
class SetBroadband:
    """A sea's broadband Youla parameter (``coef = ()``: none, faded out)."""

    pole: float
    coef: tuple[float, ...]
    fixed: tuple[float, ...]

    def apply(self, rst: YoulaRST) -> None:
        rst.set_broadband(self.pole, self.coef, self.fixed)


Change = SetQ | SetResonators | SetBroadband


class Staged:
    """Changes to the RST law: applied at once, or (while staging) kept for the next
    sample's :meth:`apply_all`."""

    __slots__ = ("_rst", "_staged", "staging")
    #: what a digest of its state leaves out: the law, which its owner holds and is hashed
    NOT_STATE: ClassVar[frozenset[str]] = frozenset({"_rst"})

    def __init__(self, rst: YoulaRST) -> None:
        self._rst = rst
        self._staged: list[Change] = []
        self.staging = False  #: set while a scheme learns after the command

    def do(self, change: Change) -> None:
        """Apply ``change`` now, or stage it while :attr:`staging`."""
        if self.staging:
            self._staged.append(change)
        else:
            change.apply(self._rst)

    def apply_all(self) -> None:
        """Apply what was staged, in order (runs between observation and command)."""
        staged, self._staged = self._staged, []
        for change in staged:
            change.apply(self._rst)

    def discard(self) -> bool:
        """Forget what was staged (a new model realises it anew); whether any was."""
        had, self._staged = bool(self._staged), []
        return had

    @property
    def pending(self) -> tuple[Change, ...]:
        """What is staged, for inspection."""
        return tuple(self._staged)
