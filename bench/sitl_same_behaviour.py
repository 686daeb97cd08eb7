"""Quick check that a SITL change keeps its behaviour: five scripted lockstep runs (seeded
link faults + injections, a clean link, a release and pole-on-the-ground run with two
vehicles, Y-up mocap with outliers and drops, an offboard-loss failsafe flown by the
internal controller); records the truth log, the /events texts,
every MAVLink message the client got and the NatNet datagrams; compares two record sets.

    PYTHONPATH=<old tree> python bench/sitl_same_behaviour.py save /tmp/before
    python bench/sitl_same_behaviour.py save /tmp/after
    python bench/sitl_same_behaviour.py compare /tmp/before /tmp/after

Wall-clock-driven traffic differs from run to run by design (the wall-second HEARTBEAT of
a waiting sim), so an extra HEARTBEAT in "mav" is not a change of behaviour.
"""

import math
import pickle
import socket
import struct
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "sitl"))
from pymavlink import mavutil
from sitl_harness import HOVER, LockstepClient, client, client_port, running_sitl

import runlog

M = mavutil.mavlink
FAULTS = {"loss": 0.05, "delay_s": 0.004, "jitter_s": 0.003, "duplicate": 0.03, "corrupt": 0.02}
INJECT = [
    {"kind": "pole_push", "t": 0.3, "value": 0.4},
    {"kind": "thrust_loss", "t": 0.6, "dur": 0.2, "value": 0.8},
    {"kind": "link_loss", "t": 0.9, "dur": 0.1},
]


def script(t, c):
    ms = round(t * 1000)
    if 100 <= ms <= 500 and ms % 100 == 0:
        c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    if 1200 <= ms <= 1600 and ms % 100 == 0:
        c.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6)


def setpoint(t):
    return (0.3 * math.sin(7 * t), 0.8 * math.sin(5 * t), 0.0), HOVER + 0.05 * math.sin(3 * t)


KEEP = (
    "HEARTBEAT",
    "ATTITUDE",
    "ATTITUDE_QUATERNION",
    "LOCAL_POSITION_NED",
    "ODOMETRY",
    "GLOBAL_POSITION_INT",
    "SYS_STATUS",
    "EXTENDED_SYS_STATE",
    "HOME_POSITION",
    "COMMAND_ACK",
    "STATUSTEXT",
    "SYSTEM_TIME",
)


def setpoint_then_silence(t):
    """Setpoints until 1.6 s, then none the autopilot takes (see script_then_refused):
    the offboard-loss failsafe lands the vehicle with its internal controller (no
    external vision: AUTO.LAND)."""
    return setpoint(t) if t < 1.6 else None


def script_then_refused(t, c):
    """``script``, and from 1.6 s an attitude setpoint (type_mask 0) per tick: refused by
    the autopilot, but an answer to the tick marker, so the lockstep sim does not wait."""
    script(t, c)
    if t >= 1.6:
        c.conn.mav.set_attitude_target_send(round(t * 1000), 1, 1, 0, [1, 0, 0, 0], 0, 0, 0, 0.5)


def fly(d, name, overrides, inject, dur=2.5, vehicles=1, sp=setpoint, sc=script):
    conn = client()
    extra = [client() for _ in range(vehicles - 1)]
    path = Path(d) / f"{name}.mcap"
    nat = []
    with running_sitl(
        [client_port(c) for c in [conn, *extra]],
        overrides,
        inject=inject,
        duration=dur,
        log_path=path,
    ) as srv:
        ns = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        ns.bind(("127.0.0.1", 0))
        ns.settimeout(0.2)
        ns.sendto(struct.pack("<HH", 0, 0), srv.natnet_address)
        stop = threading.Event()

        def rx():
            while not stop.is_set():
                try:
                    nat.append(ns.recv(65536))
                except OSError:
                    pass

        th = threading.Thread(target=rx, daemon=True)
        th.start()
        time.sleep(0.3)
        lc = LockstepClient(conn)
        lc.run(dur, sp, sc, keep=KEEP)
        time.sleep(0.3)
        stop.set()
        th.join()
    recs = list(runlog.read(path))
    truth = [r for r in recs if r[0].startswith("/truth/")]
    events = [(r[1], r[2]["message"]) for r in recs if r[0] == "/events"]
    mav = [(m.get_type(), m.get_seq(), str(m.to_dict())) for m in lc.received]
    return {"truth": truth, "events": events, "mav": mav, "natnet": nat[1:]}  # [0] = server info


def scenarios(d):
    return {
        "faults": fly(
            d, "faults", {"seed": 7, "links": {"offboard": {"up": FAULTS, "down": FAULTS}}}, INJECT
        ),
        "clean": fly(d, "clean", {"seed": 3}, INJECT),
        "rest": fly(
            d,
            "rest",
            {"seed": 9},
            [{"kind": "pole_push", "t": 0.05, "value": 3.0}],
            3.0,
            vehicles=2,
        ),
        "yup": fly(
            d,
            "yup",
            {
                "seed": 5,
                "mocap": {"port": 0, "up_axis": "y", "outlier_prob": 0.1, "drop_prob": 0.1},
            },
            None,
            2.0,
        ),
        "failsafe": fly(
            d, "failsafe", {"seed": 2}, None, 4.0, sp=setpoint_then_silence, sc=script_then_refused
        ),
    }


if sys.argv[1] == "save":
    res = scenarios(sys.argv[2])
    pickle.dump(res, open(Path(sys.argv[2]) / "res.pkl", "wb"))
    for k, v in res.items():
        print(k, {kk: len(vv) for kk, vv in v.items()})
else:
    a = pickle.load(open(Path(sys.argv[2]) / "res.pkl", "rb"))
    b = pickle.load(open(Path(sys.argv[3]) / "res.pkl", "rb"))
    ok = True
    for sc in a:
        for part in a[sc]:
            same = a[sc][part] == b[sc][part]
            print(
                f"{sc:7s} {part:7s} {len(a[sc][part]):6d} {len(b[sc][part]):6d}",
                "SAME" if same else "DIFF",
            )
            ok &= same
    print("ALL SAME" if ok else "DIFFERENCES")
