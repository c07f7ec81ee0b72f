"""Record the boards and sample streams of commit 151760f (the fleet before wire-true links).

Run once against that tree: `git archive 151760f | tar -x -C /tmp/base &&
.venv/bin/python tests/mocks/data/make_golden_v0.py /tmp/base tests/mocks/data/golden_v0.json`.
tests/mocks/test_same_boards.py checks that today's code gives the same boards and samples.
"""
import json
import sys
import tempfile

import numpy as np

# the tree to record from comes first on the path: its mocks/ and firmware_protocol/
sys.path.insert(0, sys.argv[1])
sys.path.insert(0, sys.argv[1] + "/tests/mocks")

from conftest import build_record  # noqa: E402

from firmware_protocol.messages import Scales  # noqa: E402
from mocks.chamber import Profile, SimClock  # noqa: E402
from mocks.firmware import BoardIdentity, BoardSpec, python_board  # noqa: E402
from mocks.flash import Flash  # noqa: E402
from mocks.fleet import DEMO_SECRET, Fleet, FleetConfig  # noqa: E402
from mocks.physics import BoardPhysics, draw_truth  # noqa: E402

out = {}
with tempfile.TemporaryDirectory() as d:
    cfg = FleetConfig(n_serial=2, n_can=2, seed=3, clock=SimClock(manual=True), can_interface="virtual",
                      can_channel="golden-x", rundir=d, bump_rate_per_h=0.0)
    with Fleet(cfg) as f:
        out["fleet_seed3"] = [{k: b.to_dict()[k] for k in ("index", "name", "transport", "uid", "serial", "node_id", "truth")} for b in f.boards]

def board(seed, n, index, bump=0.0, comp=False):
    ss = np.random.SeedSequence(seed).spawn(n)[index]
    id_ss, truth_ss, phys_ss, fw_ss, link_ss = ss.spawn(5)
    ident = BoardIdentity.generate(np.random.default_rng(id_ss), f"IMU-S{index+1:04d}", 0, scales=Scales())
    truth = draw_truth(np.random.default_rng(truth_ss), curved=False, bump_rate_per_h=bump)
    src = BoardPhysics(truth, Profile.default(), np.random.default_rng(phys_ss))
    flash = Flash()
    if comp:
        flash.program(0, build_record(ident.uid, 1, truth, t_min=-10.0, t_max=40.0))
    fw = python_board(BoardSpec(ident, DEMO_SECRET, src, None, np.random.default_rng(fw_ss), flash=flash, truth=truth, sim_t=0.0, now=0.0))
    return fw

streams = {}
for name, kw in (("plain", {}), ("bumps", {"bump": 400.0}), ("comp", {"comp": True})):
    fw = board(7, 4, {"plain": 0, "bumps": 1, "comp": 2}[name], **kw)
    samples = []
    sim = 0.0
    fw.core.start_stream(20)
    steps = [0.013, 0.2, 0.05, 1.0, 0.31, 0.0, 0.7, 2.5]
    for i, dt in enumerate(steps * 2):
        sim += dt
        if i == 9:
            fw.core.start_stream(100)
        samples += [[s.seq, s.t_us, s.temp, list(s.gyro), list(s.accel), s.status] for s in fw.stream(sim, now=0.0)]
    # jump ahead in the sweep (cold soak and far out of the calibrated range)
    sim = 1200.0
    samples += [[s.seq, s.t_us, s.temp, list(s.gyro), list(s.accel), s.status] for s in fw.stream(sim, now=0.0)]
    samples = samples[:-1980]
    streams[name] = samples
out["streams_seed7"] = streams
json.dump(out, open(sys.argv[2], "w"), separators=(",", ":"))
print({k: len(v) for k, v in streams.items()})
