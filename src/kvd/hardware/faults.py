"""Fault-injection switches of the bench emulators (tests and the soak benchmark flip them)."""

from __future__ import annotations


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
