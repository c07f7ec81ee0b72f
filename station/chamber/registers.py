"""The Modbus register map of a chamber controller, and how temperatures sit in registers.

Why a map of plain numbers: every controller family puts its loop in other registers and
in another encoding, and the engineer who commissions a chamber reads them from the
controller's manual. The defaults are those of a Watlow F4T (the controller in TestEquity
and many ESPEC chambers), as published in ESPEC's ChamberConnectLibrary; docs/chamber.md
lists them with a second example for controllers that hold signed tenths of a degree.

Addresses are the ones on the wire (0-based, as in the request PDU), not "4xxxx" numbers.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, fields

from .errors import ChamberLimitError, ChamberProtocolError

VALUE_TYPES = ("float32", "int16", "uint16")
WORD_ORDERS = ("little", "big")
READ_TABLES = ("holding", "input")

#: No chamber air is colder than absolute zero or hotter than this: a value outside is a
#: sensor fault code or a misconfigured map, never a temperature.
PLAUSIBLE_C = (-273.15, 1000.0)


@dataclass(frozen=True)
class RegisterMap:
    """Where one control loop lives in a controller's registers (defaults: Watlow F4T loop 1)."""

    value_type: str = "float32"
    """How a temperature is held: float32 (IEEE 754 in two registers, Watlow F4T), int16
    (signed, times `scale`) or uint16 (times `scale`)."""
    word_order: str = "little"
    """float32 only: little = low word at the lower address (Watlow F4T), big = high word first."""
    scale: float = 1.0
    """int16/uint16 only: register = round(°C x scale), e.g. 10 for tenths of a degree."""
    setpoint: int = 2782
    """Holding register of the loop's user setpoint (written, and read back to check it was taken)."""
    active_setpoint: int = 2810
    """Register of the setpoint the loop controls to right now (it moves while the controller
    ramps); -1 = the controller has none."""
    process_value: int = 2820
    """Register of the air temperature (the loop's process value)."""
    read_table: str = "holding"
    """Where the read-only values (process value, active setpoint, alarm, units) are read:
    holding (function 3) or input (function 4) registers."""
    run: int = 16594
    """Holding register that switches conditioning on and off (F4T: profile event output 1,
    which TestEquity chambers use as the chamber's on switch); -1 = no run/stop."""
    run_on: int = 63
    """Value of `run` meaning on (Watlow enumeration 63 = on)."""
    run_off: int = 62
    """Value of `run` meaning off (Watlow enumeration 62 = off)."""
    ramp_rate: int = -1
    """Holding register of the controller's ramp rate in °C/min, in the temperature encoding;
    -1 = not used (the station then ramps by stepping the setpoint)."""
    alarm: int = 1356
    """Register of alarm 1's state; -1 = none."""
    alarm_clear: tuple[int, ...] = (61, 88, 12)
    """Values of `alarm` that mean no alarm (Watlow: 61 none, 88 startup, 12 blocked); any
    other value is an active alarm (7 high, 8 low, 28 error)."""
    units: int = 6730
    """Register of the temperature units the controller uses on this port; -1 = not checked
    (the values are taken as °C)."""
    units_celsius: int = 15
    """Value of `units` meaning °C (Watlow: 15 = C, 30 = F)."""

    @property
    def width(self) -> int:
        """Registers one temperature takes."""
        return 2 if self.value_type == "float32" else 1

    def problems(self) -> list[tuple[str, str]]:
        """(key, reason) for every value that cannot work; empty when the map is usable."""
        out: list[tuple[str, str]] = []

        def need(ok: bool, key: str, why: str) -> None:
            if not ok:
                out.append((key, why))

        need(self.value_type in VALUE_TYPES, "value_type", "float32, int16 or uint16")
        need(self.word_order in WORD_ORDERS, "word_order", "little or big")
        need(self.read_table in READ_TABLES, "read_table", "holding or input")
        need(math.isfinite(self.scale) and self.scale > 0, "scale", "must be a number > 0")
        for name in ("setpoint", "process_value"):
            need(0 <= getattr(self, name) <= 65535, name, "must be a register address 0..65535")
        for name in ("active_setpoint", "run", "ramp_rate", "alarm", "units"):
            need(-1 <= getattr(self, name) <= 65535, name,
                 "must be a register address 0..65535, or -1 for none")
        for name in ("run_on", "run_off", "units_celsius"):
            need(0 <= getattr(self, name) <= 65535, name, "must be a register value 0..65535")
        need(self.run_on != self.run_off, "run_on", "must differ from run_off")
        need(all(0 <= v <= 65535 for v in self.alarm_clear), "alarm_clear",
             "register values 0..65535")
        if not out:
            out.extend(self._overlaps())
        return out

    def _overlaps(self) -> list[tuple[str, str]]:
        """Two quantities in the same register would read each other's values."""
        spans: list[tuple[str, int, int]] = []
        for f in fields(self):
            if f.name in ("setpoint", "active_setpoint", "process_value", "ramp_rate"):
                width = self.width
            elif f.name in ("run", "alarm", "units"):
                width = 1
            else:
                continue
            start = getattr(self, f.name)
            if start >= 0:
                spans.append((f.name, start, start + width))
        default = RegisterMap()
        for i, (name, a0, a1) in enumerate(spans):
            for other, b0, b1 in spans[:i]:
                if a0 < b1 and b0 < a1:
                    if getattr(self, name) == getattr(default, name) \
                            and getattr(self, other) != getattr(default, other):
                        name, other = other, name  # name the one that was changed
                    return [(name, f"overlaps {other} (register {max(a0, b0)})")]
        return []

    def encode(self, value_c: float, what: str) -> list[int]:
        """Registers holding ``value_c``; a value the encoding cannot hold is refused, not clipped."""
        if not math.isfinite(value_c):
            raise ChamberLimitError(f"{what}: {value_c!r} is not a finite number")
        if self.value_type == "float32":
            hi, lo = struct.unpack(">HH", struct.pack(">f", value_c))
            return [lo, hi] if self.word_order == "little" else [hi, lo]
        raw = round(value_c * self.scale)
        lo_lim, hi_lim = (-32768, 32767) if self.value_type == "int16" else (0, 65535)
        if not lo_lim <= raw <= hi_lim:
            raise ChamberLimitError(
                f"{what}: {value_c} does not fit a {self.value_type} register at scale "
                f"{self.scale:g} ({raw} outside {lo_lim}..{hi_lim})")
        return [raw & 0xFFFF]

    def decode(self, regs: list[int], what: str, address: int) -> float:
        """The temperature in ``regs``; NaN, infinities and impossible values are nonsense."""
        if len(regs) != self.width or not all(isinstance(r, int) and 0 <= r <= 0xFFFF
                                               for r in regs):
            raise ChamberProtocolError(
                f"{what}: register {address}: expected {self.width} register(s), got {regs!r}",
                answer=repr(regs))
        if self.value_type == "float32":
            lo, hi = (regs[0], regs[1]) if self.word_order == "little" else (regs[1], regs[0])
            value = float(struct.unpack(">f", struct.pack(">HH", hi, lo))[0])
        else:
            raw = regs[0]
            if self.value_type == "int16" and raw >= 0x8000:
                raw -= 0x10000
            value = raw / self.scale
        if not (math.isfinite(value) and PLAUSIBLE_C[0] <= value <= PLAUSIBLE_C[1]):
            raise ChamberProtocolError(
                f"{what}: register {address} holds {value!r} (raw {regs!r}), not a temperature",
                answer=repr(regs))
        return value

    def resolution(self, value_c: float) -> float:
        """The largest difference a write and its readback may show after encoding."""
        if self.value_type == "float32":
            return max(1e-6, abs(value_c) * 1e-6)
        return 0.5 / self.scale + 1e-9
