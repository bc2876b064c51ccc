#!/usr/bin/env python3
"""Third-party OpenIGTLink server for emcal's tests: every message is packed
by pyigtl (header, time stamp, CRC-64, v3 extended header and metadata).

Listens on 127.0.0.1 (a free port), prints "READY <port>", then serves
`--connections` connections one after the other (so the client's reconnect
is exercised), each with `--count` rounds of messages, and closes. Finally
prints one JSON line per message that should give emcal a sample:
{"name", "matrix" (4x4, the float32 values sent), "timestamp", "valid"}.
"""
import argparse
import json
import math
import socket
import struct
import sys

import numpy as np
import pyigtl
from pyigtl.messages import MessageBase


class TrackingDataMessage(MessageBase):
    """TDATA: pyigtl has no class for it, so only the 70-byte elements are
    laid out here (name[20], type, reserved, 12 float32 column by column);
    pyigtl's MessageBase packs the header, time stamp and CRC."""

    def __init__(self, elements, timestamp, device_name):
        MessageBase.__init__(self, timestamp=timestamp, device_name=device_name)
        self._message_type = "TDATA"
        self.elements = elements
        self._valid_message = True

    def _pack_content(self):
        out = b""
        for name, m in self.elements:
            out += struct.pack(">20sBB", name.encode("ascii"), 2, 0)
            out += struct.pack(">12f", *[m[r, c] for c in range(4) for r in range(3)])
        return out


def pose(i, k):
    """A rigid 4x4 pose, different for every (i, k)."""
    axis = np.array([1.0 + k, 2.0 - 0.3 * i, 3.0 + 0.1 * k])
    axis /= np.linalg.norm(axis)
    angle = 0.2 + 0.37 * i + 0.5 * k
    x, y, z = axis
    c, s, C = math.cos(angle), math.sin(angle), 1 - math.cos(angle)
    m = np.eye(4, dtype=np.float32)
    m[:3, :3] = [[c + x * x * C, x * y * C - z * s, x * z * C + y * s],
                 [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
                 [z * x * C - y * s, z * y * C + x * s, c + z * z * C]]
    m[:3, 3] = [10.5 * i - 40.0, 3.25 * k + 7.0, 250.0 - 1.5 * i]
    return m


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--connections", type=int, default=2)
    ap.add_argument("--count", type=int, default=5)
    ap.add_argument("--timeout", type=float, default=20.0)
    a = ap.parse_args()

    srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    srv.settimeout(a.timeout)
    print("READY", srv.getsockname()[1], flush=True)

    expected = []
    t0 = 1_700_000_000.123456
    for conn_index in range(a.connections):
        conn, _ = srv.accept()
        out = b""
        for i in range(a.count):
            n = conn_index * 1000 + i
            ts = t0 + 0.025 * n
            # v1 TRANSFORMs
            for k, name in enumerate(["StylusToTracker", "GeneratorToTracker"]):
                m = pose(n, k)
                out += pyigtl.TransformMessage(m, timestamp=ts, device_name=name).pack()
                expected.append((name, m, ts, True))
            # v3 TRANSFORM with status metadata: OK, then MISSING (invalid)
            for k, status in [(2, "OK"), (3, "MISSING")]:
                m = pose(n, k)
                msg = pyigtl.TransformMessage(m, timestamp=ts + 0.001 * k, device_name="ReceiverToTransmitter")
                msg.header_version = 2
                msg.metadata = {"TransformStatus": status}
                out += msg.pack()
                expected.append(("ReceiverToTransmitter", m, ts + 0.001 * k, status == "OK"))
            # a type emcal does not know, and a transform it does not map
            out += pyigtl.StringMessage("hello emcal", timestamp=ts, device_name="Note").pack()
            out += pyigtl.TransformMessage(pose(n, 9), timestamp=ts, device_name="NeedleToTracker").pack()
            # TDATA with two elements
            ms, mg = pose(n, 4), pose(n, 5)
            out += TrackingDataMessage([("StylusToTracker", ms), ("GeneratorToTracker", mg)],
                                       timestamp=ts + 0.01, device_name="TDATA_2Elem").pack()
            expected.append(("StylusToTracker", ms, ts + 0.01, True))
            expected.append(("GeneratorToTracker", mg, ts + 0.01, True))
        conn.sendall(out)
        # half-close, then drain what the client sent (its hello) so the
        # close is orderly and no reset can discard data in flight
        conn.shutdown(socket.SHUT_WR)
        while conn.recv(65536):
            pass
        conn.close()
    srv.close()
    for name, m, ts, valid in expected:
        print(json.dumps({"name": name, "matrix": [[float(v) for v in row] for row in m],
                          "timestamp": ts, "valid": valid}), flush=True)
    print("DONE", flush=True)


if __name__ == "__main__":
    sys.exit(main())
