"""A one-packet GigE Vision liveness probe (GVCP READREG of the bootstrap Version register).

Why not Aravis: its register reads wait 500 ms × 5 retries and its heartbeat thread reports
`control-lost` only after ~5 s, too slow to notice a dead camera within 2 s. This probe uses its
own UDP socket, so it touches no Aravis object and may run on any thread. Reads are allowed to
any host by the GigE Vision spec, so it does not disturb the controlling application.
"""

from __future__ import annotations

import itertools
import socket
import struct

GVCP_PORT = 3956
_READREG_CMD = 0x0080
_READREG_ACK = 0x0081
_VERSION_REGISTER = 0x0000
_req_ids = itertools.count(1)


def gvcp_alive(address: str, timeout_s: float = 0.2, tries: int = 2, port: int = GVCP_PORT) -> bool:
    """True when a GigE Vision device at `address` answers a register read within the timeout."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.settimeout(timeout_s)
        try:
            # connect() makes a closed port (device process gone) fail at once with ECONNREFUSED.
            sock.connect((address, port))
        except OSError:
            return False
        for _ in range(max(1, tries)):
            req_id = next(_req_ids) & 0xFFFF or 1
            packet = struct.pack(">BBHHHI", 0x42, 0x01, _READREG_CMD, 4, req_id, _VERSION_REGISTER)
            try:
                sock.send(packet)
                while True:
                    reply = sock.recv(64)
                    if len(reply) >= 12:
                        status, answer, _length, ack_id = struct.unpack(">HHHH", reply[:8])
                        if answer == _READREG_ACK and ack_id == req_id:
                            return status == 0
            except ConnectionRefusedError:
                return False
            except (TimeoutError, socket.timeout):
                continue
            except OSError:
                return False
    return False
