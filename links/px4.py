"""PX4's flight modes: HEARTBEAT/SET_MODE ``custom_mode`` ↔ names.

PX4 packs its mode into ``custom_mode`` as main mode << 16 | sub mode << 24
(src/modules/commander/px4_custom_mode.h).
"""
from __future__ import annotations

PX4_MAIN_MODES = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD",
                  7: "STABILIZED", 8: "RATTITUDE", 9: "SIMPLE", 10: "TERMINATION"}
PX4_AUTO_SUB_MODES = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND",
                      8: "FOLLOW_TARGET", 9: "PRECLAND", 10: "VTOL_TAKEOFF"}
PX4_POSCTL_SUB_MODES = {1: "ORBIT", 2: "SLOW"}
_PX4_SUB_MODES = {4: PX4_AUTO_SUB_MODES, 3: PX4_POSCTL_SUB_MODES}


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """HEARTBEAT/SET_MODE ``custom_mode`` of a PX4 main/sub mode pair."""
    return (int(main) & 0xFF) << 16 | (int(sub) & 0xFF) << 24


def px4_mode_name(custom_mode: int) -> str:
    """PX4 mode name (``"OFFBOARD"``, ``"POSCTL"``, ``"AUTO.LOITER"``, ``"POSCTL.ORBIT"`` ...)
    of a ``custom_mode``; ``"UNKNOWN(<custom_mode>)"`` for combinations PX4 does not define."""
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    name = PX4_MAIN_MODES.get(main)
    subs = _PX4_SUB_MODES.get(main, {})
    if name is None or (sub and sub not in subs) or (main == 4 and not sub):
        return f"UNKNOWN({custom_mode})"
    return f"{name}.{subs[sub]}" if sub else name


PX4_MODES = {px4_mode_name(px4_custom_mode(m)): px4_custom_mode(m) for m in PX4_MAIN_MODES if m != 4}
PX4_MODES |= {f"AUTO.{n}": px4_custom_mode(4, s) for s, n in PX4_AUTO_SUB_MODES.items()}
PX4_MODES |= {f"POSCTL.{n}": px4_custom_mode(3, s) for s, n in PX4_POSCTL_SUB_MODES.items()}
"""Mode name → PX4 ``custom_mode``."""
