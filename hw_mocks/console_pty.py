"""A pty pair standing in for the operator's serial cable.

`tty_path` is the tty side (what a terminal program such as picocom opens, or what the console
opens as if it were /dev/ttyS0); `master_fd` is the other end of the cable. Two ways to wire it:
- console on `tty_path` (pyserial, as in production) and the operator on `master_fd`
  (`operator()` gives a pexpect session on it);
- console on `master_fd` and a real terminal program on `tty_path` (`picocom()`).
"""

from __future__ import annotations

import os
import tty

import pexpect
import pexpect.fdpexpect


class ConsolePty:
    def __init__(self) -> None:
        self.master_fd, self._slave_fd = os.openpty()
        tty.setraw(self._slave_fd)  # a serial line has no line discipline of its own
        self.tty_path = os.ttyname(self._slave_fd)

    def operator(self, timeout_s: float = 5.0) -> pexpect.fdpexpect.fdspawn:
        """The operator's side of the cable, driven by pexpect."""
        return pexpect.fdpexpect.fdspawn(self.master_fd, timeout=timeout_s, encoding="ascii",
                                         codec_errors="replace")

    def picocom(self, timeout_s: float = 5.0) -> pexpect.spawn:
        """Debian's picocom as the operator's terminal on the tty side (exit: C-a C-x)."""
        return pexpect.spawn("picocom", ["-b", "115200", "-d", "8", "-p", "1", "-y", "n", "-f", "n",
                                         "--noreset", self.tty_path],
                             timeout=timeout_s, encoding="ascii", codec_errors="replace",
                             dimensions=(24, 200))

    def close(self) -> None:
        for fd in (self.master_fd, self._slave_fd):
            try:
                os.close(fd)
            except OSError:
                pass
