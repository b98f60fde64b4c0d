"""The CiA 408 device state machine (fluid power: proportional valves), pure.

One implementation, used by both sides: the virtual valve runs `Cia408Device`, the master's
arming sequence uses `arming_word` and `state_from_status` to walk the same table.

Control word 0x6040, bits 0..3: D (disabled -> enable), H (hold enable), M (device mode
active enable), R (reset fault, acts on its rising edge). Status word 0x6041, bits 3..0 =
R M H D (R there means "ready"); the states and their patterns:

    NOT_READY       0000    power-up self test (left automatically)
    INIT            1000
    DISABLED        1001    D
    HOLD            1011    D H        valve at the hold setpoint (0x6314)
    ACTIVE          1111    D H M      valve follows the setpoint
    FAULT_REACTION  0111               the fault reaction runs (EMCY sent on entry)
    FAULT_HOLD      0011               valve at the hold setpoint, fault latched
    FAULT_DISABLED  0001
    FAULT_INIT      0000

Transitions (one per evaluation; the device evaluates on every control word it gets and on
every cycle, so a word asking for ACTIVE walks INIT -> DISABLED -> HOLD -> ACTIVE in three
evaluations, and dropping a bit drops one level per evaluation, safe direction first):

    INIT -> DISABLED        D=1
    DISABLED -> HOLD        D=1, H=1
    HOLD -> ACTIVE          D=1, H=1, M=1
    ACTIVE -> HOLD          M=0            HOLD -> DISABLED   H=0     DISABLED -> INIT  D=0
    any non-fault state -> FAULT_REACTION  on a fault; FAULT_REACTION -> FAULT_HOLD when the
                            reaction is done (the next evaluation)
    FAULT_HOLD -> FAULT_DISABLED  H=0      FAULT_DISABLED -> FAULT_INIT  D=0
    FAULT_HOLD -> HOLD, FAULT_DISABLED -> DISABLED, FAULT_INIT -> INIT
                            on a rising edge of R, each fault state to its own non-fault
                            level (a reset never goes above HOLD, never to ACTIVE).

Where the valve is: `valve_setpoint(state, setpoint, hold)`: the setpoint in ACTIVE, the
hold setpoint in HOLD and FAULT_HOLD, the fail-safe null (0) in every other state.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass

__all__ = ["State", "CW", "STATUS_PATTERN", "status_word", "state_from_status", "Cia408Device",
           "arming_word", "valve_setpoint", "FAULT_STATES", "Transition"]


class CW(enum.IntFlag):
    """Control word bits (0x6040)."""

    D = 1 << 0
    H = 1 << 1
    M = 1 << 2
    R = 1 << 3


class State(enum.Enum):
    NOT_READY = "NOT_READY"
    INIT = "INIT"
    DISABLED = "DISABLED"
    HOLD = "HOLD"
    ACTIVE = "ACTIVE"
    FAULT_REACTION = "FAULT_REACTION"
    FAULT_HOLD = "FAULT_HOLD"
    FAULT_DISABLED = "FAULT_DISABLED"
    FAULT_INIT = "FAULT_INIT"


# status word bits 3..0 = R M H D
STATUS_PATTERN = {
    State.NOT_READY: 0b0000,
    State.INIT: 0b1000,
    State.DISABLED: 0b1001,
    State.HOLD: 0b1011,
    State.ACTIVE: 0b1111,
    State.FAULT_REACTION: 0b0111,
    State.FAULT_HOLD: 0b0011,
    State.FAULT_DISABLED: 0b0001,
    State.FAULT_INIT: 0b0000,
}
FAULT_STATES = frozenset({State.FAULT_REACTION, State.FAULT_HOLD, State.FAULT_DISABLED, State.FAULT_INIT})
_LEVEL = {State.INIT: 0, State.DISABLED: 1, State.HOLD: 2, State.ACTIVE: 3}
_BY_LEVEL = {v: k for k, v in _LEVEL.items()}
_RESET_TO = {State.FAULT_HOLD: State.HOLD, State.FAULT_DISABLED: State.DISABLED, State.FAULT_INIT: State.INIT}
_WORD_FOR_LEVEL = {0: 0, 1: int(CW.D), 2: int(CW.D | CW.H), 3: int(CW.D | CW.H | CW.M)}


def status_word(state: State) -> int:
    return STATUS_PATTERN[state]


def state_from_status(word: int, *, powered_up: bool = True) -> State:
    """The state a status word reports. 0000 is FAULT_INIT once the device has been seen
    ready (`powered_up`), NOT_READY before: the pattern alone cannot tell them apart, and
    either way nothing moves."""
    bits = word & 0xF
    for state, pattern in STATUS_PATTERN.items():
        if pattern == bits and state not in (State.NOT_READY, State.FAULT_INIT):
            return state
    if bits == 0:
        return State.FAULT_INIT if powered_up else State.NOT_READY
    # patterns outside the table (e.g. 1010, 0110): a master treats them as a fault
    return State.FAULT_INIT


def _requested_level(word: int) -> int:
    """The highest level the word's D H M bits allow (bits must be set from the bottom)."""
    if not word & CW.D:
        return 0
    if not word & CW.H:
        return 1
    if not word & CW.M:
        return 2
    return 3


def valve_setpoint(state: State, setpoint: float, hold_setpoint: float = 0.0) -> float:
    if state is State.ACTIVE:
        return setpoint
    if state in (State.HOLD, State.FAULT_HOLD):
        return hold_setpoint
    return 0.0


@dataclass(frozen=True)
class Transition:
    before: State
    after: State
    cause: str


class Cia408Device:
    """The device side. `control(word)` and `evaluate()` step the table; `fault(code)`
    enters FAULT_REACTION (returns True when that is a new fault: the device sends EMCY)."""

    def __init__(self) -> None:
        self.state = State.NOT_READY
        self.word = 0
        self._previous_r = True  # an R already high at power-up is not an edge
        self.fault_code = 0
        self.history: list[Transition] = []

    def _go(self, state: State, cause: str) -> None:
        if state is not self.state:
            self.history.append(Transition(self.state, state, cause))
            self.state = state

    def power_up(self) -> None:
        """Self test done: NOT_READY -> INIT."""
        if self.state is State.NOT_READY:
            self._go(State.INIT, "power-up")

    def control(self, word: int) -> None:
        """A control word arrives (SDO or RPDO): R edge first, then one evaluation."""
        word &= 0xFFFF
        r = bool(word & CW.R)
        edge = r and not self._previous_r
        self._previous_r = r
        self.word = word
        if edge and self.state in _RESET_TO:
            self.fault_code = 0
            self._go(_RESET_TO[self.state], "R rising edge")
            return
        self.evaluate()

    def evaluate(self) -> None:
        """One step of the table with the current control word (once per cycle)."""
        s = self.state
        if s is State.NOT_READY:
            return
        if s is State.FAULT_REACTION:
            self._go(State.FAULT_HOLD, "fault reaction done")
            return
        if s is State.FAULT_HOLD:
            if not self.word & CW.H or not self.word & CW.D:
                self._go(State.FAULT_DISABLED, "H=0")
            return
        if s is State.FAULT_DISABLED:
            if not self.word & CW.D:
                self._go(State.FAULT_INIT, "D=0")
            return
        if s is State.FAULT_INIT:
            return
        level, wanted = _LEVEL[s], _requested_level(self.word)
        if wanted > level:
            self._go(_BY_LEVEL[level + 1], f"control word 0x{self.word:04X}")
        elif wanted < level:
            self._go(_BY_LEVEL[level - 1], f"control word 0x{self.word:04X}")

    def fault(self, code: int) -> bool:
        """A fault (RPDO timeout, heartbeat loss, ...): FAULT_REACTION unless already in a
        fault state. True when this is a new fault (send EMCY with `code`)."""
        if self.state in FAULT_STATES:
            return False
        self.fault_code = int(code)
        self._go(State.FAULT_REACTION, f"fault 0x{code:04X}")
        return True

    @property
    def status(self) -> int:
        return STATUS_PATTERN[self.state]


def arming_word(state: State, previous_word: int, goal: State = State.ACTIVE) -> int:
    """The master's next control word to walk a device in `state` towards `goal` (ACTIVE,
    HOLD, DISABLED or INIT), one step per word, with R edges for the fault states.

    - a fault state: R needs a rising edge, so a word with R follows one without it; the
      word's D H M bits ask for the level the reset leads to (FAULT_HOLD -> HOLD: D H;
      FAULT_DISABLED -> DISABLED: D; FAULT_INIT -> INIT: none), never higher, so the reset
      itself cannot move the valve;
    - FAULT_REACTION / NOT_READY: wait (the last level word, no R);
    - otherwise the word of the next level on the way to the goal.
    """
    target = _LEVEL.get(goal, 3)
    if state in _RESET_TO:
        base = _WORD_FOR_LEVEL[min(_LEVEL[_RESET_TO[state]], target)]
        if previous_word & CW.R:
            return base  # R low first: the next word makes the edge
        return base | int(CW.R)
    if state not in _LEVEL:
        return previous_word & ~int(CW.R) & _WORD_FOR_LEVEL[min(target, 2)]
    level = _LEVEL[state]
    if level < target:
        return _WORD_FOR_LEVEL[level + 1]
    return _WORD_FOR_LEVEL[target]
