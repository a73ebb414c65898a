"""The fake OAK's fixtures for the OAKDriver tests (the fake itself: oak_fakes.py; both skip
without depthai)."""

import pytest


@pytest.fixture
def bus(monkeypatch):
    """The fake USB bus with two OAKs, ID_A and ID_B, seen by depthai's device discovery."""
    dai = pytest.importorskip("depthai")
    from oak_fakes import ID_A, ID_B, FakeBus, FakeDevice

    b = FakeBus([FakeDevice(ID_A, "1.1"), FakeDevice(ID_B, "1.2")])
    monkeypatch.setattr(dai.Device, "getAllConnectedDevices", staticmethod(b.list))
    yield b
    for dev in b.devices.values():
        assert not dev.errors, dev.errors


@pytest.fixture
def make(bus):
    """``make(device_id=ID_A, **options)``: an OAKDriver on the fake bus, closed after the test."""
    from oak_fakes import ID_A, FakeSource

    from panocal.capture.oak import OAKDriver

    drivers = []

    def _make(device_id=ID_A, **kw):
        kw.setdefault("settle_timeout_s", 1.0)
        d = OAKDriver(device_id, source=FakeSource(bus), **kw)
        drivers.append(d)
        return d

    yield _make
    for d in drivers:
        d.close()
