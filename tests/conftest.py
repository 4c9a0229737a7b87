"""Fixtures every package's tests share: none so far.

The layout: ``tests/<package>/test_<module>.py`` holds the tests of ``<package>/<module>.py``
(``tests/controller/test_rst.py`` for ``controller/rst.py``); ``tests/system/`` the suites
that run several processes together or need the machine's help (a private network
namespace, a real vcan0, systemd); a test file at the top (``test_layout.py``) checks the
code base as a whole. A package's ``conftest.py`` holds the fixtures only its tests use;
the plain helpers that tests call with arguments are in ``tests/helpers/``, and no test
module imports another.
"""
