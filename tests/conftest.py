"""Fixtures and hooks every package's tests share.

The layout: ``tests/<package>/test_<module>.py`` holds the tests of ``<package>/<module>.py``
(``tests/controller/test_rst.py`` for ``controller/rst.py``); ``tests/system/`` the suites
that run several processes together or need the machine's help (a private network
namespace, a real vcan0, systemd); a test file at the top (``test_layout.py``) checks the
code base as a whole. A package's ``conftest.py`` holds the fixtures only its tests use;
the plain helpers that tests call with arguments are in ``tests/helpers/``, and no test
module imports another.

``scripts/check`` runs the suite on every core (``pytest -n auto --dist loadgroup``). A test
marked ``wallclock`` (it waits on or measures wall time, or starts processes) is put in one
xdist group, so those tests run one after another on a single worker while the other
workers run the simulated-time tests beside them.
"""

from __future__ import annotations

import pytest

#: The xdist group of every ``wallclock`` test: one worker runs them, one at a time.
WALLCLOCK_GROUP = "wallclock"


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Every ``wallclock`` test into the one xdist group (a no-op without ``--dist loadgroup``)."""
    if not items or not items[0].config.pluginmanager.hasplugin("xdist"):
        return
    for item in items:
        if item.get_closest_marker("wallclock") is not None:
            item.add_marker(pytest.mark.xdist_group(WALLCLOCK_GROUP))
