#!/usr/bin/env python3
"""Third-party OpenIGTLink client for emcal's tests: connects to emcal's
server on 127.0.0.1, optionally says hello with a header-version-2 message
(as 3D Slicer does, so the server switches to v3 metadata; `--hello-string`
sends a v2 STRING, a type emcal does not decode), and decodes
every message with pyigtl (header parse, CRC-64 check, unpack).

Prints "CONNECTED", then one JSON line per TRANSFORM:
{"device", "timestamp", "matrix" (4x4), "metadata", "header_version"},
per STATUS {"device", "timestamp", "code", "subcode", "error_name",
"message", "metadata", "header_version"}, a line {"type": ...} for
other types, and "DONE" after `--count`
transforms or when the server closes.
"""
import argparse
import json
import socket
import struct
import sys

import pyigtl
from pyigtl.messages import CRC64, MessageBase


class RawContent(MessageBase):
    """A message whose content pyigtl does not decode: kept as bytes."""

    def _unpack_content(self, content):
        self.content = content


def recv_exact(sock, n):
    data = b""
    while len(data) < n:
        chunk = sock.recv(n - len(data))
        if not chunk:
            return None
        data += chunk
    return data


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--count", type=int, required=True)
    ap.add_argument("--hello", action="store_true")
    ap.add_argument("--hello-string", action="store_true",
                    help="say hello with a header-version-2 STRING (a type emcal does not decode)")
    ap.add_argument("--timeout", type=float, default=20.0)
    a = ap.parse_args()

    sock = socket.create_connection(("127.0.0.1", a.port), timeout=a.timeout)
    if a.hello:
        hello = pyigtl.TransformMessage(device_name="Hello")
        hello.header_version = 2
        hello.metadata = {"Client": "pyigtl"}
        sock.sendall(hello.pack())
    if a.hello_string:
        hello = pyigtl.StringMessage("hello from pyigtl", device_name="Hello")
        hello.header_version = 2
        hello.metadata = {"Client": "pyigtl"}
        sock.sendall(hello.pack())
    print("CONNECTED", flush=True)

    transforms = 0
    while transforms < a.count:
        header = recv_exact(sock, MessageBase.IGTL_HEADER_SIZE)
        if header is None:
            break
        fields = MessageBase.parse_header(header)
        crc = struct.unpack(">Q", header[50:58])[0]
        body = recv_exact(sock, fields["body_size"])
        if body is None:
            break
        if CRC64(body) != crc:
            print(json.dumps({"error": "bad CRC", "type": fields["message_type"]}), flush=True)
            continue
        if fields["message_type"] == "STATUS":
            # pyigtl has no STATUS class: its header, extended header and
            # metadata parsing, with the content decoded here from the
            # OpenIGTLink STATUS layout (uint16 code, int64 subcode,
            # char[20] error name, NUL-terminated message)
            msg = RawContent()
            msg.unpack(fields, body)
            code, subcode = struct.unpack(">Hq", msg.content[:10])
            name = msg.content[10:30].split(b"\0", 1)[0].decode()
            text = msg.content[30:].split(b"\0", 1)[0].decode()
            print(json.dumps({"type": "STATUS", "device": msg.device_name, "timestamp": msg.timestamp,
                              "code": code, "subcode": subcode, "error_name": name, "message": text,
                              "metadata": msg.metadata, "header_version": msg.header_version}), flush=True)
            continue
        msg = MessageBase.create_message(fields["message_type"])
        if msg is None:
            print(json.dumps({"type": fields["message_type"], "device": fields["device_name"],
                              "header_version": fields["header_version"]}), flush=True)
            continue
        msg.unpack(fields, body)
        if fields["message_type"] == "TRANSFORM":
            transforms += 1
            print(json.dumps({"type": "TRANSFORM", "device": msg.device_name, "timestamp": msg.timestamp,
                              "matrix": [[float(v) for v in row] for row in msg.matrix],
                              "metadata": msg.metadata, "header_version": msg.header_version}), flush=True)
    sock.close()
    print("DONE", flush=True)


if __name__ == "__main__":
    sys.exit(main())
