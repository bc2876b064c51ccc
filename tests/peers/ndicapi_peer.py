#!/usr/bin/env python3
"""Peer check for emcal's NDI emulator, using NDI's own C API (ndicapi, via
its Python wrapper ndicapy from PyPI package `ndicapi`).

Usage: ndicapi_peer.py PORT N_POLLS ROM...

Opens PORT with ndiOpen, runs the usual PLUS/scikit-surgery initialisation
(INIT, COMM, PHSR/PHF, PHRQ + ndiPVWRFromFile per .rom, PINIT, PENA,
TSTART), then sends N_POLLS `BX:0801` and N_POLLS `TX:0801` commands and
prints, per reply, one JSON line with what ndicapi's getters parsed:
{"kind": "BX"|"TX", "handles": {"<handle>": {"transform": [q0,qx,qy,qz,tx,ty,tz,err]
 | "MISSING" | "DISABLED", "port_status": int, "frame": int}}}
"""
import json
import sys

import ndicapy as n


def check(dev, what):
    err = n.ndiGetError(dev)
    if err != n.NDI_OKAY:
        sys.exit(f"{what}: {n.ndiErrorString(err)}")


def main():
    port, polls, roms = sys.argv[1], int(sys.argv[2]), sys.argv[3:]
    dev = n.ndiOpen(port)
    if not dev:
        sys.exit(f"ndiOpen({port}) failed")
    n.ndiCommand(dev, "INIT:")
    check(dev, "INIT")
    n.ndiCommand(dev, "COMM:50000")
    check(dev, "COMM")
    n.ndiCommand(dev, "PHSR:01")
    for i in range(n.ndiGetPHSRNumberOfHandles(dev)):
        n.ndiCommand(dev, "PHF:%02X" % n.ndiGetPHSRHandle(dev, i))
    handles = []
    for rom in roms:
        n.ndiCommand(dev, "PHRQ:*********1****")
        check(dev, "PHRQ")
        h = n.ndiGetPHRQHandle(dev)
        n.ndiPVWRFromFile(dev, h, rom)
        check(dev, "PVWR " + rom)
        handles.append(h)
    n.ndiCommand(dev, "PHSR:02")
    for i in range(n.ndiGetPHSRNumberOfHandles(dev)):
        n.ndiCommand(dev, "PINIT:%02X" % n.ndiGetPHSRHandle(dev, i))
        check(dev, "PINIT")
    n.ndiCommand(dev, "PHSR:03")
    for i in range(n.ndiGetPHSRNumberOfHandles(dev)):
        n.ndiCommand(dev, "PENA:%02X%c" % (n.ndiGetPHSRHandle(dev, i), "D"))
        check(dev, "PENA")
    n.ndiCommand(dev, "TSTART:")
    check(dev, "TSTART")
    for kind in ("BX", "TX"):
        for _ in range(polls):
            n.ndiCommand(dev, kind + ":0801")
            check(dev, kind)
            get_t = n.ndiGetBXTransform if kind == "BX" else n.ndiGetTXTransform
            get_s = n.ndiGetBXPortStatus if kind == "BX" else n.ndiGetTXPortStatus
            get_f = n.ndiGetBXFrame if kind == "BX" else n.ndiGetTXFrame
            out = {}
            for h in handles:
                hb = bytes([h])  # the getters take the handle as a 1-byte string
                t = get_t(dev, hb)
                out[str(h)] = {
                    "transform": list(t) if isinstance(t, tuple) else t,
                    "port_status": get_s(dev, hb),
                    "frame": get_f(dev, hb),
                }
            print(json.dumps({"kind": kind, "handles": out}), flush=True)
    n.ndiCommand(dev, "TSTOP:")
    n.ndiClose(dev)


if __name__ == "__main__":
    main()
