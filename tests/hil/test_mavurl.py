"""MAVLink endpoint URLs: the forms that work, and the others refused naming them."""

from __future__ import annotations

import pytest


@pytest.mark.parametrize(
    "url", ["serial:/dev/ttyUSB0", "serial::57600", "serial:/dev/ttyUSB0:12345", "tcp:x:1"]
)
def test_bad_link_urls_are_refused_with_the_forms_that_work(url: str) -> None:
    from hil.ground.mav import MavError, parse_url

    with pytest.raises(MavError, match="expected"):
        parse_url(url)
    assert parse_url("serial:/dev/ttyAMA0:115200") == ("serial", "/dev/ttyAMA0", 115200)
