"""The Vulkan device the runtime tests trace on: lavapipe with the validation layer on.

Why one place: a module's tests share one device (creating it costs a second), a machine with
no ray tracing device skips rather than fails, and a validation message left over when the
module ends fails it.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest


def validated_lavapipe() -> Iterator[Any]:
    """Body of a module-scoped `device` fixture: yield the device, then close it and assert
    the validation layer said nothing."""
    from runtime.device import Device, DeviceError

    try:
        dev = Device(prefer="lavapipe", validation=True)
    except DeviceError as exc:
        pytest.skip(f"no Vulkan ray tracing device: {exc}")
    yield dev
    dev.close()
    assert dev.messages == [], dev.messages


def lavapipe_or_skip() -> None:
    """Skip the caller unless the vulkan binding is installed and lavapipe can trace rays
    (the check opens and closes a device, for tests that render through their own one)."""
    pytest.importorskip("vulkan")
    from runtime.device import Device, DeviceError

    try:
        Device(prefer="lavapipe").close()
    except DeviceError as exc:
        pytest.skip(f"no Vulkan ray tracing device: {exc}")
