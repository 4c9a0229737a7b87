"""docs/can.md is generated from the DBC."""

from __future__ import annotations

from protocols import candoc
from tests.helpers import ROOT


def test_docs_can_md_is_generated_from_the_dbc() -> None:
    assert (ROOT / "docs" / "can.md").read_text() == candoc.render(), (
        "docs/can.md is stale: run `python -m protocols.candoc > docs/can.md`"
    )
