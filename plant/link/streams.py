"""Message streams with PX4's default rates, changeable per link with MAV_CMD_SET_MESSAGE_INTERVAL.

Rates follow PX4's "onboard" MAVLink mode on 14540 and "normal" mode on 14550 (mavlink_main.cpp), rounded.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mavlink

ONBOARD_RATES_HZ: dict[int, float] = {
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 5.0,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 100.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 50.0,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0,
    mavlink.MAVLINK_MSG_ID_HIGHRES_IMU: 50.0,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 50.0,
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 5.0,
    mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: 0.5,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
    mavlink.MAVLINK_MSG_ID_TIMESYNC: 10.0,
    mavlink.MAVLINK_MSG_ID_ALTITUDE: 10.0,
    mavlink.MAVLINK_MSG_ID_VFR_HUD: 10.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET: 10.0,
}

GCS_RATES_HZ: dict[int, float] = {
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 15.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 10.0,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 5.0,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 5.0,
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 1.0,
    mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: 0.5,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
    mavlink.MAVLINK_MSG_ID_ALTITUDE: 1.0,
    mavlink.MAVLINK_MSG_ID_VFR_HUD: 4.0,
}

MAX_RATE_HZ = 500.0


@dataclass
class StreamTable:
    """Per-link schedule: next due time per message id, in integer microseconds of the plant clock."""

    rates_hz: dict[int, float]
    next_due_us: dict[int, int] = field(default_factory=dict)
    # Earliest next-due time over all streams, so a block with nothing due costs one comparison. Cleared (None)
    # whenever the schedule may have changed from outside (set_rate, or next_due_us edited by its owner).
    _earliest_us: int | None = field(default=None, init=False, repr=False, compare=False)

    def set_rate(self, msg_id: int, rate_hz: float, now_us: int) -> None:
        """rate <= 0 stops the stream (MAVLink: interval -1 disables)."""
        self._earliest_us = None
        if rate_hz <= 0.0:
            self.rates_hz.pop(msg_id, None)
            self.next_due_us.pop(msg_id, None)
            return
        self.rates_hz[msg_id] = min(rate_hz, MAX_RATE_HZ)
        self.next_due_us[msg_id] = now_us

    def interval_us(self, msg_id: int) -> int:
        rate = self.rates_hz.get(msg_id, 0.0)
        return round(1e6 / rate) if rate > 0.0 else -1

    def due(self, now_us: int) -> list[int]:
        """Message ids due at ``now_us``; advances their schedule on a fixed grid (no drift)."""
        earliest = self._earliest_us
        next_due = self.next_due_us
        # The shortcut holds only while every stream has a due time (a cleared or new entry is due at once).
        if earliest is not None and now_us < earliest and len(next_due) == len(self.rates_hz):
            return []
        rates = self.rates_hz
        if len(next_due) == len(rates) and list(next_due) == list(rates):
            # every stream has a due time, in the streams' order: pick the due ones in one pass (a comprehension),
            # then move only those on
            out = [msg_id for msg_id, nxt in next_due.items() if now_us >= nxt]
            for msg_id in out:
                period = round(1e6 / rates[msg_id])
                nxt = next_due[msg_id] + period
                if nxt <= now_us:  # fell behind (e.g. frozen clock): resynchronise instead of bursting
                    nxt = now_us + period
                next_due[msg_id] = nxt
        else:  # a stream without a due time (new, or the schedule cleared) is due now
            out = []
            get = next_due.get
            for msg_id, rate in rates.items():
                nxt = get(msg_id, now_us)
                if now_us >= nxt:
                    out.append(msg_id)
                    period = round(1e6 / rate)
                    nxt += period
                    if nxt <= now_us:  # fell behind (e.g. frozen clock): resynchronise instead of bursting
                        nxt = now_us + period
                    next_due[msg_id] = nxt
        # every stream has a due time now; one C-level min over them (an entry the owner added for no stream can
        # only make the shortcut above rarer, never skip a due stream)
        self._earliest_us = min(next_due.values()) if next_due else None
        return out
