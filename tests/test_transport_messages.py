"""What a transport error tells the user."""

from __future__ import annotations

from uwb2mav.ble.transports._pygatt import translate
from uwb2mav.errors import TransportError


def test_pygatt_errors_name_the_device_and_action_with_readable_numbers() -> None:
    from pygatt.exceptions import NotConnectedError

    err = translate(NotConnectedError("Timed out connecting to C4:0B:3A:1D:00:02 after 4.999997346996679 seconds."),
                    "C4:0B:3A:1D:00:02", "connect")
    assert isinstance(err, TransportError)
    assert str(err) == ("C4:0B:3A:1D:00:02: connect failed: NotConnectedError: Timed out connecting to "
                        "C4:0B:3A:1D:00:02 after 5.00 seconds.")
    assert "value 1.5 at 0x0e" in str(translate(ValueError("value 1.5 at 0x0e"), "X", "read"))
