"""The daemon's local control socket: one JSON request line in, one JSON reply line out.

Request:  {"cmd": "status"} | {"cmd": "trigger", "source": "cli"} | {"cmd": "<name>", ...params}
Reply:    {"ok": true, "result": {...}}  or  {"ok": false, "error": "...", "hint": "..."}

A unix stream socket (not TCP): only local users with file permission on it may talk to the box.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import socketserver
import threading
from pathlib import Path
from typing import Any, Callable

from appliance.errors import CourtsideError, HardwareUnavailable, UsageError
from appliance.log import log_event

log = logging.getLogger("courtside.daemon.socket")

Handler = Callable[[dict[str, Any]], Any]
MAX_REQUEST_BYTES = 64 * 1024


class DaemonNotRunning(HardwareUnavailable):
    """No daemon answers on the socket."""


class DaemonError(CourtsideError):
    """The daemon answered with an error."""


class _RequestHandler(socketserver.StreamRequestHandler):
    server: "_Server"

    def handle(self) -> None:
        self.request.settimeout(5.0)
        try:
            line = self.rfile.readline(MAX_REQUEST_BYTES)
        except OSError:
            return
        reply = self.server.owner.dispatch(line)
        try:
            self.wfile.write(json.dumps(reply, default=str).encode() + b"\n")
        except OSError:
            pass  # the client went away; nothing to tell it


class _Server(socketserver.ThreadingMixIn, socketserver.UnixStreamServer):
    daemon_threads = True
    allow_reuse_address = True
    owner: "StatusServer"


class StatusServer:
    """Serves registered commands on a unix socket in a background thread."""

    def __init__(self, path: str | Path, mode: int = 0o660) -> None:
        self.path = Path(path)
        self.mode = mode
        self._handlers: dict[str, Handler] = {}
        self._server: _Server | None = None
        self._thread: threading.Thread | None = None

    def register(self, cmd: str, handler: Handler) -> None:
        self._handlers[cmd] = handler

    def dispatch(self, raw: bytes) -> dict[str, Any]:
        try:
            req = json.loads(raw.decode("utf-8"))
            if not isinstance(req, dict) or not isinstance(req.get("cmd"), str):
                raise ValueError("not an object with a cmd")
        except (UnicodeDecodeError, ValueError):
            return {"ok": False, "error": "malformed request", "hint": 'send one JSON line like {"cmd": "status"}'}
        handler = self._handlers.get(req["cmd"])
        if handler is None:
            return {"ok": False, "error": f"unknown command {req['cmd']!r}",
                    "hint": "known: " + ", ".join(sorted(self._handlers))}
        try:
            return {"ok": True, "result": handler(req)}
        except CourtsideError as exc:
            return {"ok": False, "error": exc.message, "hint": exc.hint}
        except Exception as exc:  # a bug in one handler must not kill the socket
            log.error("socket_handler_failed", exc_info=True, extra={"cmd": req["cmd"]})
            return {"ok": False, "error": f"internal error: {exc!r}", "hint": "see the daemon's log"}

    def start(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.exists() or self.path.is_symlink():
            if _answers(self.path):
                raise HardwareUnavailable(
                    f"another courtside daemon is already listening on {self.path}",
                    hint="stop it first (systemctl stop courtside) or set daemon.socket to another path",
                )
            self.path.unlink()  # stale socket from a crashed run
        self._server = _Server(str(self.path), _RequestHandler)
        self._server.owner = self
        os.chmod(self.path, self.mode)
        self._thread = threading.Thread(target=self._server.serve_forever, kwargs={"poll_interval": 0.2},
                                        name="status-socket", daemon=True)
        self._thread.start()
        log_event(log, "status_socket_listening", path=str(self.path))

    def stop(self) -> None:
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._server = None
        try:
            self.path.unlink()
        except FileNotFoundError:
            pass


def _answers(path: Path) -> bool:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(0.5)
    try:
        s.connect(str(path))
        return True
    except OSError:
        return False
    finally:
        s.close()


def request(path: str | Path, cmd: str, timeout_s: float = 10.0, **params: Any) -> Any:
    """Client side: send one command, return its result or raise DaemonNotRunning/DaemonError."""
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(timeout_s)
    try:
        try:
            s.connect(str(path))
        except (FileNotFoundError, ConnectionRefusedError) as exc:
            raise DaemonNotRunning(
                f"no courtside daemon answers on {path} ({exc.strerror})",
                hint="start it (systemctl start courtside) or pass the config whose daemon.socket it uses",
            ) from None
        except PermissionError:
            raise DaemonNotRunning(
                f"no permission to talk to the daemon on {path}",
                hint="run as root or as a member of group courtside",
            ) from None
        s.sendall(json.dumps({"cmd": cmd, **params}).encode() + b"\n")
        buf = bytearray()
        while not buf.endswith(b"\n"):
            chunk = s.recv(65536)
            if not chunk:
                break
            buf += chunk
    except socket.timeout:
        raise DaemonError(f"the daemon did not answer {cmd!r} within {timeout_s:g} s",
                          hint="check `journalctl -u courtside`") from None
    finally:
        s.close()
    try:
        reply = json.loads(buf.decode())
    except ValueError:
        raise DaemonError("the daemon sent a malformed reply", hint="check `journalctl -u courtside`") from None
    if not reply.get("ok"):
        raise DaemonError(str(reply.get("error")), hint=reply.get("hint"))
    return reply.get("result")


__all__ = ["StatusServer", "request", "DaemonNotRunning", "DaemonError", "UsageError"]
