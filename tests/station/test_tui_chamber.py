"""The TUI's chamber line and the reason the station waits, with Pilot."""

from __future__ import annotations

from pathlib import Path

from station.chamber.base import SafeOutcome
from station.chamber.drive import DriveView

from .test_tui import Rig, screen_text, start_batch, sync, until

SIZE = (100, 24)


class FakeDrive:
    def __init__(self, view: DriveView) -> None:
        self.current = view

    def view(self) -> DriveView:
        return self.current

    def stop(self) -> None:
        return None


RAMP = DriveView(url="scpi-tcp://10.0.0.5:5025?loop=1&output=1", available=True,
                 setpoint_c=-3.2, air_c=-0.4, phase="ramp", chamber_phase="cooling",
                 reason="cooling towards -8.0 °C: 3 of 3 board(s) need low cooling",
                 remaining_s=1234.0, leg=0, steps=10)


@sync
async def test_the_chamber_line_shows_setpoint_air_phase_time_left_and_why(tmp_path: Path) -> None:
    rig = Rig(tmp_path)
    async with rig.app.run_test(size=SIZE) as pilot:
        await start_batch(rig, pilot)
        drive = FakeDrive(RAMP)
        rig.batches[-1].chamber_drive = drive  # type: ignore[assignment]
        await until(pilot, lambda: "scpi-tcp://10.0.0.5" in screen_text(rig.app))
        text = screen_text(rig.app)
        assert "sp -3.2 °C" in text and "air -0.4 °C" in text
        assert "ramp (cooling)" in text and "left 00:20:34" in text
        assert "waiting: cooling towards -8.0 °C: 3 of 3 board(s) need low cooling" in text
        # the header's chamber reading is the chamber's air, not the boards' mean
        assert "chamber -0.4 °C" in text
        # the chamber goes away: the plan pauses and says why
        drive.current = DriveView(url=RAMP.url, available=False, setpoint_c=-3.2, air_c=-0.4,
                                  phase="paused", chamber_phase="cooling",
                                  reason="paused: chamber unreachable (connection refused)",
                                  remaining_s=1234.0, leg=0, steps=11)
        await until(pilot, lambda: "paused (cooling)" in screen_text(rig.app))
        assert "waiting: paused: chamber unreachable (connection refused)" in screen_text(rig.app)
        drive.current = DriveView(url=RAMP.url, available=True, setpoint_c=25.0, air_c=24.0,
                                  phase="done", chamber_phase="holding", reason="plan complete",
                                  remaining_s=0.0, leg=2, steps=99,
                                  safe=SafeOutcome(True, "setpoint", 25.0, "setpoint 25 °C"))
        await until(pilot, lambda: "safe state: setpoint 25 °C" in screen_text(rig.app))


@sync
async def test_no_chamber_no_chamber_line(tmp_path: Path) -> None:
    rig = Rig(tmp_path)
    async with rig.app.run_test(size=SIZE) as pilot:
        await start_batch(rig, pilot)
        await pilot.pause()
        assert "waiting:" not in screen_text(rig.app)
