"""Helpers that tests call with arguments: not tests, pytest collects nothing here.

Fixtures live in the ``conftest.py`` files (``tests/conftest.py`` for what every package
uses, a package's own for what only it uses). pytest discourages importing from a
conftest, so the plain functions and classes that several test modules share live in this
package instead, one module per subject; no test module imports another.
"""

from __future__ import annotations

from pathlib import Path

#: the checkout (the DBC, docs/, configs/ and deploy/ are found from it)
ROOT = Path(__file__).resolve().parents[2]
