"""Link faults: seeded loss, delay + jitter, duplication, corruption with the right statistics."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mav2

from sitl.config import LinkDirectionConfig
from sitl.link_faults import FaultyLink

N = 20_000


def frames(n: int) -> list[bytes]:
    packer = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    return [
        bytes(mav2.MAVLink_attitude_message(k, 0.1, 0.2, 0.3, 0, 0, 0).pack(packer))
        for k in range(n)
    ]


def run(cfg: LinkDirectionConfig, seed: int = 1, n: int = N, dt: float = 0.01):
    link = FaultyLink(cfg, LinkDirectionConfig(), seed, (1, 0))
    d = link.up
    sent = frames(n)
    out = []  # (t_due_window, data)
    for k, data in enumerate(sent):
        t = k * dt
        d.push(data, t)
        out += [(t, x) for x in d.pop_due(t)]
    out += [(math.inf, x) for x in d.pop_due(math.inf)]
    return d, sent, out


def binomial_ok(count: int, n: int, p: float) -> bool:
    return abs(count - n * p) <= 5 * math.sqrt(n * p * (1 - p)) + 1


def test_loss_duplication_corruption_rates():
    cfg = LinkDirectionConfig(loss=0.1, duplicate=0.05, corrupt=0.02)
    d, sent, out = run(cfg)
    s = d.stats
    assert s.sent == N
    assert binomial_ok(s.lost, N, 0.1)
    assert binomial_ok(s.duplicated, N - s.lost, 0.05)
    assert s.delivered == N - s.lost + s.duplicated == len(out)
    copies = N - s.lost + s.duplicated
    assert binomial_ok(s.corrupted, copies, 0.02)
    good = set(sent)
    bad = [x for _, x in out if x not in good]
    assert len(bad) == s.corrupted  # one byte flipped makes a frame no sent frame equals
    parser = mav2.MAVLink(None)
    for x in bad[:200]:  # the CRC (or the header) catches every flipped byte
        with pytest.raises(mav2.MAVError):
            m = parser.decode(bytearray(x))
            if isinstance(m, mav2.MAVLink_unknown):
                raise mav2.MAVError("unknown id")


def test_delay_and_jitter_in_the_callers_clock():
    cfg = LinkDirectionConfig(delay_s=0.05, jitter_s=0.01)
    link = FaultyLink(cfg, LinkDirectionConfig(), 3, (1, 0))
    d = link.up
    sent = frames(2000)
    delays = []
    pending = {}
    for k, data in enumerate(sent):
        t = k * 0.001
        d.push(data, t)
        pending[data] = t
        for x in d.pop_due(t):
            delays.append(t - pending[x])
    delays = np.array(delays)
    assert abs(delays.mean() - 0.05) < 0.002  # 1 ms polling granularity
    assert 0.007 < delays.std() < 0.013
    assert delays.min() >= 0.0


def test_same_seed_same_faults_other_seed_other_faults():
    cfg = LinkDirectionConfig(loss=0.2, duplicate=0.1, corrupt=0.1, delay_s=0.01, jitter_s=0.01)
    _, _, a = run(cfg, seed=5, n=3000)
    _, _, b = run(cfg, seed=5, n=3000)
    _, _, c = run(cfg, seed=6, n=3000)
    assert a == b
    assert a != c


def test_outage_drops_everything_and_counts_it():
    link = FaultyLink(LinkDirectionConfig(), LinkDirectionConfig(), 0, (1, 0))
    link.set_outage(True)
    for k, data in enumerate(frames(100)):
        link.up.push(data, k * 0.01)
        link.down.push(data, k * 0.01)
    assert link.up.pop_due(10.0) == [] and link.down.pop_due(10.0) == []
    assert link.up.stats.forced_loss == link.down.stats.forced_loss == 100
    link.set_outage(False)
    link.up.push(b"x", 11.0)
    assert link.up.pop_due(11.0) == [b"x"]


@settings(max_examples=40, deadline=None)
@given(
    loss=st.floats(0, 1),
    dup=st.floats(0, 1),
    delay=st.floats(0, 0.2),
    jitter=st.floats(0, 0.1),
    seed=st.integers(0, 2**31 - 1),
)
def test_conservation_and_order_properties(loss, dup, delay, jitter, seed):
    cfg = LinkDirectionConfig(loss=loss, duplicate=dup, delay_s=delay, jitter_s=jitter)
    d, sent, out = run(cfg, seed=seed, n=300)
    s = d.stats
    assert s.sent == 300
    assert len(out) == s.delivered == s.sent - s.lost + s.duplicated
    if jitter == 0:  # a constant delay keeps the order
        idx = [sent.index(x) for _, x in out]
        assert idx == sorted(idx)


def test_waiting_sims_wall_second_heartbeat_respects_an_injected_outage():
    """The heartbeat a waiting lockstep sim sends once per wall second goes past the
    random faults, not through a link_loss: it would restart the client's watchdog."""
    import socket

    from planner.config import PoleConfig, VehicleConfig
    from sitl.config import load_sitl_config
    from sitl.server import SitlServer

    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    sink.settimeout(0.5)
    cfg = load_sitl_config(None, {"mocap": {"port": 0}})
    srv = SitlServer(
        cfg, VehicleConfig(), PoleConfig(),
        mavlink_urls=[f"udpout:127.0.0.1:{sink.getsockname()[1]}"], duration=0.0,
    )  # fmt: skip
    try:
        vehicle = srv.vehicles[0]
        parser = mav2.MAVLink(None)

        def heartbeats() -> int:
            sink.settimeout(0.2)
            n = 0
            try:
                while True:
                    for m in parser.parse_buffer(sink.recv(65536)) or []:
                        n += m.get_type() == "HEARTBEAT"
            except TimeoutError:
                return n

        vehicle.endpoints[0].link.set_outage(True)
        vehicle.send_heartbeat_now()
        assert heartbeats() == 0
        vehicle.endpoints[0].link.set_outage(False)
        vehicle.send_heartbeat_now()
        assert heartbeats() == 1
    finally:
        srv.close()
        sink.close()
