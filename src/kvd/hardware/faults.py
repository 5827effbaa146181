"""Fault-injection switches of the bench emulators (tests and the soak benchmark flip them)."""

from __future__ import annotations

import socket
import threading


class FaultInjection:
    """Switches that break an emulated link; the emulator thread reads them.

    Attributes:
        garble_next: Corrupt the next N replies (one bit flipped).
        drop_next: Swallow the next N replies.
        mute: Swallow every reply.
        mute_during_motion: Swallow replies while a motor runs (the final DONE passes).
        reply_delay_s: Wait this long before each reply.
        split_replies: Write each reply in two chunks.
        garble_rx_next: Flip 1-3 random bits in the next N chunks received from the host (line
            noise on the command direction; the robot emulator only).
    """

    def __init__(self) -> None:
        self.garble_next = 0
        self.drop_next = 0
        self.mute = False
        self.mute_during_motion = False
        self.reply_delay_s = 0.0
        self.split_replies = False
        self.garble_rx_next = 0


class InjectingProxy:
    """A man in the middle of a console link who does not hold the key (tests, soak).

    Relays TCP connections to the console on 127.0.0.1:``target_port`` and, on the first
    connection only, injects ``KVDC2 <n> STOP <a MAC of zeros>`` just before the client's
    ``inject_before``-th sealed line, ``<n>`` being that line's seq (issue 33, item 4).
    """

    def __init__(self, target_port: int, inject_before: int) -> None:
        self.target_port, self.inject_before = target_port, inject_before
        self.server = socket.create_server(("127.0.0.1", 0))
        self.port = self.server.getsockname()[1]
        self.connections = 0
        self.injected = 0
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                client, _ = self.server.accept()
            except OSError:
                return
            upstream = socket.create_connection(("127.0.0.1", self.target_port))
            first = self.connections == 0
            self.connections += 1
            threading.Thread(target=self._pipe, args=(upstream, client, False), daemon=True).start()
            threading.Thread(target=self._pipe, args=(client, upstream, first), daemon=True).start()

    def _pipe(self, src: socket.socket, dst: socket.socket, inject: bool) -> None:
        lines, buffer = 0, b""
        try:
            while data := src.recv(4096):
                if not inject:
                    dst.sendall(data)
                    continue
                buffer += data
                while b"\n" in buffer:
                    line, buffer = buffer.split(b"\n", 1)
                    if line.startswith(b"KVDC2 ") and line.split(b" ")[1].isdigit():
                        lines += 1
                        if lines == self.inject_before:
                            seq = line.split(b" ")[1]
                            dst.sendall(b"KVDC2 " + seq + b" STOP " + b"0" * 64 + b"\n")
                            self.injected += 1
                    dst.sendall(line + b"\n")
        except OSError:
            pass
        finally:
            for s in (src, dst):
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass

    def close(self) -> None:
        self.server.close()
