"""The long fuzz target: the station's decoders fed hostile bytes for as long as you like.

The regular suite (tests/station/test_fuzz.py) runs about 12,000 hypothesis cases in
under a minute on every commit. This runs the same properties for longer, two ways:

    python -m bench.fuzz_long                      # hypothesis, 50x the examples (~600,000)
    python -m bench.fuzz_long --scale 200          # more
    python -m bench.fuzz_long --minutes 30         # repeat with fresh seeds for 30 minutes
    python -m bench.fuzz_long --atheris -- -max_total_time=600 -jobs=2   # coverage-guided

`--atheris` needs the optional `atheris` package (pip install atheris; Linux, CPython
3.8-3.11 wheels). It drives one entry point that splits each input into a target byte
and a body: the serial reader path (FrameDecoder -> split_payloads -> WindowBuilder, with
the body cut into reads), the CAN notifier path (frames of 1 + len bytes), the UDS client
against scripted hostile answers, and the fixed-layout records. Arguments after `--`
go to libFuzzer (corpus directories, -max_total_time, -jobs, -dict ...).

Every property is the one of the regular suite: nothing but a counted error, a
`StationError` or a `MessageError`/`NvmError` may come out, and never a hang. A
failure prints the hypothesis reproduction (or leaves libFuzzer's crash-* file) and
the exit code is non-zero. README.md ("What happens when things go wrong") lists what each target covers.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import subprocess
import sys
import time
from pathlib import Path
from types import ModuleType

ROOT = Path(__file__).resolve().parents[1]
FUZZ_TESTS = ROOT / "tests" / "station" / "test_fuzz.py"
BOARD_FUZZ = "tests/mocks/test_firmware.py::test_fuzz_never_raises"


def _hypothesis(scale: float, seed: int | None, extra: list[str]) -> int:
    env = dict(os.environ, IMUCAL_FUZZ_SCALE=f"{scale:g}")
    cmd = [sys.executable, "-m", "pytest", "-q", "-s", "-p", "no:cacheprovider",
           "-o", "timeout=0", str(FUZZ_TESTS), BOARD_FUZZ, *extra]
    if seed is not None:
        cmd.append(f"--hypothesis-seed={seed}")
    print("$", " ".join(cmd), f"(IMUCAL_FUZZ_SCALE={scale:g})", flush=True)
    return subprocess.call(cmd, cwd=ROOT, env=env)


def _load_properties() -> ModuleType:
    spec = importlib.util.spec_from_file_location("station_fuzz_properties", FUZZ_TESTS)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.path.insert(0, str(ROOT))
    spec.loader.exec_module(mod)
    return mod


def _atheris(argv: list[str]) -> int:
    try:
        import atheris  # type: ignore[import-not-found]
    except ImportError:
        print("atheris is not installed: pip install atheris (or run without --atheris)",
              file=sys.stderr)
        return 2
    import logging

    import can

    from firmware_protocol.errors import MessageError, NvmError
    from firmware_protocol.messages import Scales
    from station.errors import StationError
    from station.transport.client import BoardClient

    p = _load_properties()
    logging.disable(logging.CRITICAL)  # udsoncan logs every refused answer
    calls = sorted(p.CALLS)
    decoders = sorted(p.DECODERS)

    def one(data: bytes) -> None:
        fdp = atheris.FuzzedDataProvider(data)
        target = fdp.ConsumeIntInRange(0, 3)
        if target == 0:  # serial reader + windows
            cuts = [fdp.ConsumeIntInRange(0, 4096) for _ in range(fdp.ConsumeIntInRange(0, 8))]
            body = fdp.ConsumeBytes(fdp.remaining_bytes())
            link = p.run_reader(p._chunks(body, cuts, 1))
            s = link.stats
            assert s.samples + s.uds + s.bad_length + s.unknown_type == s.frames
            p.check_windows(link.drain(), Scales())
        elif target == 1:  # CAN frames through the notifier path
            link, dispatch = p.can_link()
            while fdp.remaining_bytes() >= 3:
                arb = fdp.ConsumeIntInRange(0, 0x7FF)
                flags = fdp.ConsumeIntInRange(0, 3)
                payload = fdp.ConsumeBytes(fdp.ConsumeIntInRange(0, 12))
                dispatch.on_message_received(can.Message(
                    arbitration_id=arb | (0x1000_0000 if flags & 1 else 0), data=payload,
                    is_extended_id=bool(flags & 1), is_error_frame=bool(flags & 2), check=False))
            block = link.drain()
            assert block.size == link._assembler.stats.samples
            p.check_windows(block, Scales())
        elif target == 2:  # the UDS client against a hostile board
            name = calls[fdp.ConsumeIntInRange(0, len(calls) - 1)]
            script: list[bytes | None] = []
            for _ in range(fdp.ConsumeIntInRange(0, 8)):
                n = fdp.ConsumeIntInRange(0, 700)
                script.append(None if n == 0 else fdp.ConsumeBytes(n))
            client = BoardClient(p.ScriptedConnection(script), request_timeout=0.01, retries=2,
                                 p2_star=0.02)
            try:
                p.invoke(client, name)
            except StationError:
                pass
        else:  # fixed-layout records
            fn, _ = p.DECODERS[decoders[fdp.ConsumeIntInRange(0, len(decoders) - 1)]]
            raw = fdp.ConsumeBytes(fdp.remaining_bytes())
            try:
                fn(raw)
            except MessageError:
                pass
            try:
                p.nvm.decode_record(raw, p.UID)
            except NvmError:
                pass

    atheris.instrument_all()  # coverage feedback from every module loaded so far
    atheris.Setup([sys.argv[0], *argv], one)
    atheris.Fuzz()
    return 0  # pragma: no cover - atheris.Fuzz() exits the process


def main(argv: list[str] | None = None) -> int:
    args_in = list(sys.argv[1:] if argv is None else argv)
    extra: list[str] = []
    if "--" in args_in:
        i = args_in.index("--")
        args_in, extra = args_in[:i], args_in[i + 1 :]
    ap = argparse.ArgumentParser(prog="python -m bench.fuzz_long", description=__doc__.splitlines()[0])
    ap.add_argument("--scale", type=float, default=50.0,
                    help="examples per property, as a multiple of the regular suite (default 50)")
    ap.add_argument("--minutes", type=float, default=0.0,
                    help="repeat with fresh seeds until this much time has passed")
    ap.add_argument("--seed", type=int, default=None, help="hypothesis seed of the first round")
    ap.add_argument("--atheris", action="store_true", help="coverage-guided fuzzing with atheris")
    args = ap.parse_args(args_in)
    if args.atheris:
        return _atheris(extra)
    deadline = time.monotonic() + 60.0 * args.minutes
    seed = args.seed
    rounds = 0
    while True:
        rounds += 1
        code = _hypothesis(args.scale, seed, extra)
        if code != 0 or time.monotonic() >= deadline:
            print(f"fuzz_long: {rounds} round(s), exit {code}")
            return code
        seed = (seed or int(time.time())) + 1


if __name__ == "__main__":
    sys.exit(main())
