"""Allegro Hand v4 over CAN: the wire protocol as pure functions, and the host PD driver.

Protocol (the Allegro Hand v4 CAN protocol as the Allegro SDK implements it: allegro_hand_ros_v4
``candrv/candef.h`` and ``AllegroHandDrv.cpp``; 1 Mbit/s, 11-bit ids, little-endian payloads):

* wire id = ``(msg_id << 2) | device_id``; on receive ``msg_id = (id & ~3) >> 2``.
* ``0x40`` / ``0x41`` servo on / off (host -> hand, no payload).
* ``0x81`` set periodic read: 3 x uint16 ms {position, imu, temperature}; zero stops.
* ``0x20 + f`` finger f position (hand -> host): 4 x int16 counts,
  ``rad = counts * (333.3 / 65536) * pi / 180``.
* ``0x60 + f`` finger f torque (host -> hand): 4 x int16 PWM = tau [Nm] * 1200.
* Fingers on the bus: index 0, middle 1, ring 2, thumb 3 (= joints 4f .. 4f+3).

The driver (:class:`AllegroCAN`) runs one thread that owns reception: it collects the four
position frames of a cycle, filters them with the Allegro joint filter (unit DC gain), and -- only once all four
have arrived, as the SDK does -- computes the host PD law
``tau = clip((kp * (q_des - q_f) - kd * dq_f) / 1200, +-torque_limit)`` and sends the four torque
frames. The hand streams positions every 3 ms, so the PD loop runs at 333 Hz, paced by the hand.
The same thread runs the watchdog (joint data older than ``watchdog_s`` or a failing guard ->
zero torque + servo off, latched fault).
"""
from __future__ import annotations

import collections
import math
import struct
import threading
import time
from dataclasses import dataclass
from typing import Callable, NamedTuple

import numpy as np

from twin.hand import HandSpec
from twin.hand.spec import N_JOINTS, PD_DIVISOR

# ----------------------------------------------------------------------------- constants
ID_POSITION = 0x20  # + finger, hand -> host
ID_IMU = 0x30
ID_TEMPERATURE = 0x38  # + finger
ID_SERVO_ON = 0x40
ID_SERVO_OFF = 0x41
ID_TORQUE = 0x60  # + finger, host -> hand
ID_CONFIG = 0x68
ID_INFO = 0x80  # RTR
ID_PERIODIC_READ = 0x81
ID_SERIAL = 0x88  # RTR
ID_SET_POSITION = 0xE0  # + finger (unused in v4 SDKs)

N_FINGERS = 4
RAD_PER_COUNT = (333.3 / 65536.0) * math.pi / 180.0  # ~8.877e-5 rad per count
TORQUE_TO_PWM = PD_DIVISOR  # 1200 PWM units per Nm (v4, 12 V)
PWM_LIMIT = 1200  # global PWM limit (v4)
FINGER_NAMES = ("index", "middle", "ring", "thumb")

_KNOWN_OTHER = {ID_IMU, ID_CONFIG, ID_INFO, ID_SERIAL, ID_SET_POSITION} | {ID_TEMPERATURE + f for f in range(4)}


class CanProtocolError(ValueError):
    """A frame that does not follow the Allegro v4 protocol; the message names the id and field."""


class MalformedFrameError(CanProtocolError):
    """A known message id with the wrong length (DLC) or an impossible value."""


class UnknownFrameError(CanProtocolError):
    """A message id that is not part of the Allegro v4 protocol."""


class HardwareFault(RuntimeError):
    """The hardware link failed (stale data, vanished peer, send error): torque is off, servo is off."""


# ----------------------------------------------------------------------------- records
class CanId(NamedTuple):
    """An 11-bit wire id split into the protocol message id and the hand's device id (0..3)."""

    msg_id: int
    device_id: int


class CanFrame(NamedTuple):
    """One classic CAN frame as sent or received: 11-bit ``arbitration_id`` and ``data`` (0..8 bytes)."""

    arbitration_id: int
    data: bytes = b""
    is_remote: bool = False

    def to_message(self):
        """This frame as a ``can.Message`` (standard id)."""
        import can  # imported on use: python-can is heavy to load

        return can.Message(arbitration_id=self.arbitration_id, data=self.data, is_extended_id=False,
                           is_remote_frame=self.is_remote, dlc=0 if self.is_remote else len(self.data))


class ServoCommand(NamedTuple):
    """Servo (system) on / off."""

    on: bool
    device_id: int = 0


class PeriodicRead(NamedTuple):
    """Set periodic read: stream periods in ms (0 = off) for position, IMU, temperature."""

    position_ms: int
    imu_ms: int = 0
    temperature_ms: int = 0
    device_id: int = 0


class TorqueCommand(NamedTuple):
    """Torque frame of one finger: ``pwm`` 4 x int (PWM units = Nm * 1200)."""

    finger: int
    pwm: tuple[int, int, int, int]
    device_id: int = 0

    @property
    def torque_Nm(self) -> np.ndarray:
        """(4,) float torque in Nm."""
        return np.asarray(self.pwm, dtype=np.float64) / TORQUE_TO_PWM


class FingerPosition(NamedTuple):
    """Position frame of one finger: ``counts`` 4 x int16 encoder counts."""

    finger: int
    counts: tuple[int, int, int, int]
    device_id: int = 0

    @property
    def q_rad(self) -> np.ndarray:
        """(4,) float joint angles in rad (v4 scaling)."""
        return np.asarray(self.counts, dtype=np.float64) * RAD_PER_COUNT


class OtherFrame(NamedTuple):
    """A valid protocol id this package does not interpret (IMU, temperature, info, serial, config)."""

    msg_id: int
    data: bytes
    device_id: int = 0
    is_remote: bool = False


Decoded = ServoCommand | PeriodicRead | TorqueCommand | FingerPosition | OtherFrame


# ----------------------------------------------------------------------------- pure functions
def wire_id(msg_id: int, device_id: int = 0) -> int:
    """The 11-bit arbitration id ``(msg_id << 2) | device_id``."""
    if not 0 <= device_id <= 3:
        raise ValueError(f"device_id must be 0..3, got {device_id}")
    if not 0 <= msg_id <= 0x1FF:
        raise ValueError(f"msg_id must be 0..0x1FF, got {msg_id:#x}")
    return (msg_id << 2) | device_id


def split_wire_id(arbitration_id: int) -> CanId:
    """Inverse of :func:`wire_id`."""
    if not 0 <= arbitration_id <= 0x7FF:
        raise UnknownFrameError(f"CAN id {arbitration_id:#x}: not an 11-bit standard id")
    return CanId((arbitration_id & ~3) >> 2, arbitration_id & 3)


def counts_from_rad(q_rad: np.ndarray) -> np.ndarray:
    """Joint angles (..., n) rad -> int16 encoder counts (rounded, saturated at +-32767)."""
    c = np.rint(np.asarray(q_rad, dtype=np.float64) / RAD_PER_COUNT)
    return np.clip(c, -32767, 32767).astype(np.int64)


def rad_from_counts(counts: np.ndarray) -> np.ndarray:
    """int16 encoder counts (..., n) -> rad."""
    return np.asarray(counts, dtype=np.float64) * RAD_PER_COUNT


def pwm_from_torque(torque_Nm: np.ndarray, pwm_max: np.ndarray | int = PWM_LIMIT) -> np.ndarray:
    """Torque (..., n) Nm -> int PWM = round(tau * 1200), clipped to +-pwm_max and +-1200."""
    lim = np.minimum(np.asarray(pwm_max, dtype=np.int64), PWM_LIMIT)
    pwm = np.rint(np.nan_to_num(np.asarray(torque_Nm, dtype=np.float64), nan=0.0) * TORQUE_TO_PWM)
    return np.clip(pwm, -lim, lim).astype(np.int64)


def encode_servo(on: bool, device_id: int = 0) -> CanFrame:
    """Servo on (0x40) / off (0x41), no payload."""
    return CanFrame(wire_id(ID_SERVO_ON if on else ID_SERVO_OFF, device_id), b"")


def encode_periodic_read(position_ms: int, imu_ms: int = 0, temperature_ms: int = 0,
                         device_id: int = 0) -> CanFrame:
    """Set periodic read (0x81): 3 x uint16 LE periods in ms; all zero stops streaming."""
    for name, v in (("position_ms", position_ms), ("imu_ms", imu_ms), ("temperature_ms", temperature_ms)):
        if not 0 <= int(v) <= 0xFFFF:
            raise ValueError(f"{name} must be 0..65535 ms, got {v}")
    return CanFrame(wire_id(ID_PERIODIC_READ, device_id),
                    struct.pack("<HHH", int(position_ms), int(imu_ms), int(temperature_ms)))


def _check_finger(finger: int) -> int:
    if not 0 <= int(finger) < N_FINGERS:
        raise ValueError(f"finger must be 0..3 (index, middle, ring, thumb), got {finger}")
    return int(finger)


def encode_torque_pwm(finger: int, pwm: np.ndarray, device_id: int = 0) -> CanFrame:
    """Torque frame 0x60+finger from 4 PWM values (int16 LE; must lie within +-1200)."""
    f = _check_finger(finger)
    p = np.asarray(pwm).reshape(4).astype(np.int64)
    if np.abs(p).max() > PWM_LIMIT:
        raise ValueError(f"PWM {p.tolist()} outside +-{PWM_LIMIT}")
    return CanFrame(wire_id(ID_TORQUE + f, device_id), struct.pack("<4h", *(int(v) for v in p)))


def encode_torque(finger: int, torque_Nm: np.ndarray, device_id: int = 0,
                  pwm_max: np.ndarray | int = PWM_LIMIT) -> CanFrame:
    """Torque frame 0x60+finger from (4,) torques in Nm (PWM = round(tau*1200), clipped)."""
    return encode_torque_pwm(finger, pwm_from_torque(np.asarray(torque_Nm).reshape(4), pwm_max), device_id)


def encode_torques(torque_Nm: np.ndarray, device_id: int = 0,
                   pwm_max: np.ndarray | int = PWM_LIMIT) -> tuple[CanFrame, ...]:
    """The 4 torque frames (index, middle, ring, thumb) for (16,) torques in Nm."""
    pwm = pwm_from_torque(np.asarray(torque_Nm, dtype=np.float64).reshape(N_JOINTS), pwm_max)
    return tuple(encode_torque_pwm(f, pwm[4 * f:4 * f + 4], device_id) for f in range(N_FINGERS))


def encode_position(finger: int, q_rad: np.ndarray, device_id: int = 0) -> CanFrame:
    """Position frame 0x20+finger (hand side) from (4,) joint angles in rad."""
    f = _check_finger(finger)
    c = counts_from_rad(np.asarray(q_rad).reshape(4))
    return CanFrame(wire_id(ID_POSITION + f, device_id), struct.pack("<4h", *(int(v) for v in c)))


MAX_DLC = 8  # classic CAN (ISO 11898-1): at most 8 data bytes; the Allegro does not use CAN FD


def _need_len(msg_id: int, data: bytes, n: int, what: str) -> None:
    if len(data) != n:
        raise MalformedFrameError(f"CAN {what} frame (msg id {msg_id:#04x}): field 'DLC' is {len(data)}, expected {n}")


def decode_frame(arbitration_id: int, data: bytes | bytearray = b"", *, is_remote: bool = False,
                 is_extended: bool = False) -> Decoded:
    """Decode one frame into a named record.

    Raises only CanProtocolError subclasses, naming the id and the field: UnknownFrameError for
    ids outside the protocol (or extended / non-integer ids), MalformedFrameError for a known id
    with the wrong DLC, more than 8 data bytes, a remote frame carrying data, or a torque frame
    whose PWM lies outside +-1200 (the v4 global PWM limit). Every int16 position is accepted
    (+-2.9 rad, beyond every joint limit: range checks against the hand belong to the driver).
    """
    if isinstance(arbitration_id, bool) or not isinstance(arbitration_id, (int, np.integer)):
        raise UnknownFrameError(f"CAN id {arbitration_id!r}: field 'arbitration_id' is not an integer")
    arbitration_id = int(arbitration_id)
    if is_extended:
        raise UnknownFrameError(f"CAN id {arbitration_id:#x}: extended ids are not used by the Allegro")
    msg_id, dev = split_wire_id(arbitration_id)
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise MalformedFrameError(f"CAN id {arbitration_id:#x}: field 'data' must be bytes, got {type(data).__name__}")
    data = bytes(data)
    if len(data) > MAX_DLC:
        raise MalformedFrameError(f"CAN id {arbitration_id:#x} (msg id {msg_id:#04x}): field 'DLC' is {len(data)}, "
                                  f"a classic CAN frame carries at most {MAX_DLC} bytes")
    if is_remote:
        if data:
            raise MalformedFrameError(f"CAN remote frame id {arbitration_id:#x} (msg id {msg_id:#04x}): field 'data' "
                                      f"has {len(data)} bytes, a remote frame carries none")
        if msg_id in _KNOWN_OTHER or ID_POSITION <= msg_id < ID_POSITION + 4:
            return OtherFrame(msg_id, data, dev, True)
        raise UnknownFrameError(f"CAN remote frame id {arbitration_id:#x} (msg id {msg_id:#04x}) is not an Allegro request")
    if msg_id in (ID_SERVO_ON, ID_SERVO_OFF):
        _need_len(msg_id, data, 0, "servo")
        return ServoCommand(msg_id == ID_SERVO_ON, dev)
    if msg_id == ID_PERIODIC_READ:
        _need_len(msg_id, data, 6, "periodic-read")
        return PeriodicRead(*struct.unpack("<HHH", data), device_id=dev)
    if ID_TORQUE <= msg_id < ID_TORQUE + N_FINGERS:
        _need_len(msg_id, data, 8, "torque")
        pwm = struct.unpack("<4h", data)
        for j, v in enumerate(pwm):
            if abs(v) > PWM_LIMIT:
                raise MalformedFrameError(f"CAN torque frame (msg id {msg_id:#04x}, {FINGER_NAMES[msg_id - ID_TORQUE]}): "
                                          f"field 'pwm[{j}]' = {v} outside +-{PWM_LIMIT}")
        return TorqueCommand(msg_id - ID_TORQUE, pwm, dev)
    if ID_POSITION <= msg_id < ID_POSITION + N_FINGERS:
        _need_len(msg_id, data, 8, "position")
        return FingerPosition(msg_id - ID_POSITION, struct.unpack("<4h", data), dev)
    if msg_id in _KNOWN_OTHER:
        return OtherFrame(msg_id, data, dev, False)
    raise UnknownFrameError(f"CAN id {arbitration_id:#x} (msg id {msg_id:#04x}) is not an Allegro v4 message")


def decode_message(msg) -> Decoded:
    """:func:`decode_frame` for a ``can.Message`` (CAN FD frames are UnknownFrameError)."""
    try:
        arb, data, dlc = msg.arbitration_id, msg.data, msg.dlc
        remote, extended = bool(msg.is_remote_frame), bool(msg.is_extended_id)
    except AttributeError as exc:
        raise MalformedFrameError(f"not a CAN message ({type(msg).__name__}): {exc}") from None
    if getattr(msg, "is_fd", False):
        raise UnknownFrameError(f"CAN id {arb!r}: field 'is_fd': CAN FD frames are not used by the Allegro")
    if remote:
        return decode_frame(arb, b"", is_remote=True, is_extended=extended)
    if data is None:
        data = b""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise MalformedFrameError(f"CAN id {arb!r}: field 'data' must be bytes, got {type(data).__name__}")
    if isinstance(dlc, bool) or not isinstance(dlc, int) or not 0 <= dlc <= len(data):
        raise MalformedFrameError(f"CAN id {arb!r}: field 'dlc' = {dlc!r} does not fit {len(data)} data bytes")
    return decode_frame(arb, bytes(data[:dlc]), is_remote=False, is_extended=extended)


def pd_torque(q_des_rad: np.ndarray, q_filt_rad: np.ndarray, dq_filt_rad_s: np.ndarray, kp: np.ndarray,
              kd: np.ndarray, torque_limit_Nm: np.ndarray) -> np.ndarray:
    """Host PD law (allegro_node_pd.cpp): (16,) Nm ``clip((kp*(q_des-q_f) - kd*dq_f)/1200, +-limit)``."""
    tau = (np.asarray(kp) * (np.asarray(q_des_rad) - np.asarray(q_filt_rad)) - np.asarray(kd) * np.asarray(dq_filt_rad_s)) / PD_DIVISOR
    lim = np.asarray(torque_limit_Nm, dtype=np.float64)
    return np.clip(tau, -lim, lim)


class FilteredJoints(NamedTuple):
    """Output of :class:`JointFilter`: (16,) rad and (16,) rad/s."""

    q_filt_rad: np.ndarray
    dq_filt_rad_s: np.ndarray


# The joint filter of the Allegro SDK (allegro_node.cpp): q_f = a*q_f + b*q_prev + b*q. Its DC gain
# 2b / (1 - a) is 0.99, so a PD loop on q_f holds the joint at q_des / 0.99: 1 % beyond every target,
# 0.017 rad past a 1.72 rad joint limit. The driver uses the unit-gain coefficient b = (1 - a) / 2 with
# the same pole, so a target clamped to the joint limits keeps the hand within them.
SDK_FILTER_A = 0.6
SDK_FILTER_B = 0.198
UNIT_GAIN_FILTER_B = (1.0 - SDK_FILTER_A) / 2.0  # 0.2


class JointFilter:
    """The Allegro driver's joint filter (allegro_node.cpp form), per joint::

        q_f  = a*q_f  + b*q_prev   + b*q                 (SDK: a = 0.6, b = 0.198)
        v    = (q_f - q_f_prev) / dt
        dq_f = a*dq_f + b*v_raw_prev + b*v               (v_raw = (q - q_prev)/dt)

    The defaults reproduce the SDK, whose DC gain is (2b)/(1-a) = 0.99 (q_f settles 1 % short of q);
    :class:`AllegroCAN` uses ``b = UNIT_GAIN_FILTER_B`` (see the note above). The first sample
    initialises the state (q_f = q, dq_f = 0).
    """

    def __init__(self, n: int = N_JOINTS, a: float = SDK_FILTER_A, b: float = SDK_FILTER_B):
        self.n, self.a, self.b = n, float(a), float(b)
        self._q_prev: np.ndarray | None = None
        self._qf = np.zeros(n)
        self._dqf = np.zeros(n)
        self._v_raw_prev = np.zeros(n)

    def reset(self, q_rad: np.ndarray | None = None) -> None:
        """Forget the history; with ``q_rad`` (n,) start from rest at that pose."""
        if q_rad is None:
            self._q_prev = None
        else:
            q = np.asarray(q_rad, dtype=np.float64).reshape(self.n)
            self._q_prev, self._qf = q.copy(), q.copy()
        self._dqf = np.zeros(self.n)
        self._v_raw_prev = np.zeros(self.n)

    def update(self, q_rad: np.ndarray, dt_s: float) -> FilteredJoints:
        """Feed one (n,) sample taken ``dt_s`` after the previous one."""
        q = np.asarray(q_rad, dtype=np.float64).reshape(self.n)
        if self._q_prev is None:
            self.reset(q)
            return FilteredJoints(self._qf.copy(), self._dqf.copy())
        if not dt_s > 0:
            raise ValueError(f"dt_s must be > 0, got {dt_s}")
        qf_prev = self._qf
        qf = self.a * qf_prev + self.b * self._q_prev + self.b * q
        v = (qf - qf_prev) / dt_s
        dqf = self.a * self._dqf + self.b * self._v_raw_prev + self.b * v
        self._v_raw_prev = (q - self._q_prev) / dt_s
        self._q_prev, self._qf, self._dqf = q, qf, dqf
        return FilteredJoints(qf.copy(), dqf.copy())


# ----------------------------------------------------------------------------- driver records
@dataclass(frozen=True)
class JointState:
    """One complete set of 4 position frames.

    q_rad (16,) decoded angles; q_filt_rad (16,) / dq_filt_rad_s (16,) after the joint filter;
    time_s host monotonic receive time of the completing frame; bus_time_s its bus timestamp (s).
    """

    seq: int
    time_s: float
    bus_time_s: float
    q_rad: np.ndarray
    q_filt_rad: np.ndarray
    dq_filt_rad_s: np.ndarray


@dataclass(frozen=True)
class PdCycle:
    """One PD cycle, (16,) each: the inputs, ``torque_Nm`` the PD law's output (clipped to the
    torque limits) and ``pwm`` = round(torque_Nm * 1200), the int16 values sent on the wire."""

    seq: int
    time_s: float
    dt_s: float
    q_rad: np.ndarray
    q_filt_rad: np.ndarray
    dq_filt_rad_s: np.ndarray
    q_des_rad: np.ndarray
    torque_Nm: np.ndarray
    pwm: np.ndarray


@dataclass(frozen=True)
class CanStats:
    """Counters of the driver (since open)."""

    rx_frames: int
    position_sets: int
    bad_frames: int  # known id, wrong DLC
    unknown_frames: int  # not an Allegro id
    foreign_frames: int  # another device id
    tx_frames: int
    tx_errors: int
    pd_cycles: int
    pd_rate_hz: float  # PD cycles per second over the last ~1 s
    last_error: str | None
    fault: str | None


Guard = Callable[[float, float], "str | None"]  # (now monotonic s, age limit s) -> fault reason or None


class AllegroCAN:
    """Host-side Allegro v4 driver over python-can with the PD loop in its own thread.

    Typical use (what :class:`twin.backends.real.RealBackend` does)::

        drv = AllegroCAN(spec, interface="pcan", channel="PCAN_USBBUS1").open()
        drv.servo_on(); drv.set_periodic_read(3)
        st = drv.wait_for_state(2.0)
        drv.enable_pd(st.q_rad)          # hold the current pose; watchdog armed
        drv.set_target(q_des)            # (16,) rad, clipped to the joint limits
        ...
        drv.close()                      # zero torque, servo off, stream off

    Thread model: one daemon thread ``allegro-can`` owns ``bus.recv``; it decodes frames, runs the
    filter and the PD law when a position set completes, and checks the watchdog (joint data age
    and registered guards) every iteration (at least every ``poll_s``). Sends are serialised by a
    lock so servo/zero-torque commands from other threads are safe. Faults latch until
    :meth:`clear_fault`. If the PD thread itself was not scheduled for more than ``STARVED_S``
    (host overload), the watchdog waits that long again before judging, so that data already
    queued can be read (limit relaxed to ``2 * watchdog_s`` for ``STARVED_S``).
    """

    STARVED_S = 0.02

    def __init__(self, spec: HandSpec, *, interface: str = "pcan", channel: str = "PCAN_USBBUS1",
                 bitrate: int = 1_000_000, device_id: int = 0, position_period_ms: int = 3,
                 watchdog_s: float = 0.1, poll_s: float = 0.001, log_cycles: int = 8192,
                 bus_kwargs: dict | None = None):
        if not 0 <= device_id <= 3:
            raise ValueError(f"device_id must be 0..3, got {device_id}")
        self.spec = spec
        self.interface, self.channel, self.bitrate, self.device_id = interface, channel, int(bitrate), int(device_id)
        self.position_period_ms = int(position_period_ms)
        self.watchdog_s = float(watchdog_s)
        self.poll_s = float(poll_s)
        self.bus_kwargs = dict(bus_kwargs or {})
        self._kp = np.asarray(spec.kp, dtype=np.float64)
        self._kd = np.asarray(spec.kd, dtype=np.float64)
        self._tau_lim = np.asarray(spec.torque_limit_Nm, dtype=np.float64)
        self._pwm_max = np.minimum(np.rint(self._tau_lim * TORQUE_TO_PWM), PWM_LIMIT).astype(np.int64)
        self._lo = np.asarray(spec.lower_rad, dtype=np.float64)
        self._hi = np.asarray(spec.upper_rad, dtype=np.float64)
        self._bus = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._tx_lock = threading.Lock()
        self._pd_lock = threading.RLock()  # a PD cycle's 4 frames vs. disabling the loop
        self._state_cv = threading.Condition()
        self.fault_event = threading.Event()
        self._filter = JointFilter(b=UNIT_GAIN_FILTER_B)  # unit DC gain: holds q at q_des
        self._guards: list[Guard] = []
        self._cycles: collections.deque[PdCycle] = collections.deque(maxlen=log_cycles)
        self._cycle_times: collections.deque[float] = collections.deque(maxlen=1024)
        self._reset_set()
        self._latest: JointState | None = None
        self._seq = 0
        self._last_set_bus_t: float | None = None
        self._target = np.clip(np.asarray(spec.home_rad, dtype=np.float64), self._lo, self._hi)
        self._pd_on = False
        self._fault: str | None = None
        self.fault_time_s: float | None = None
        self._armed_since = 0.0
        self._judge_after = 0.0
        self._n = collections.Counter()
        self._last_error: str | None = None
        self.errors: collections.deque[str] = collections.deque(maxlen=64)

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> "AllegroCAN":
        """Open the bus and start the receive/PD thread. Raises HardwareFault naming the interface."""
        if self._thread is not None:
            return self
        import can  # imported on use: python-can is heavy to load

        try:
            self._bus = can.Bus(interface=self.interface, channel=self.channel, bitrate=self.bitrate,
                                **self.bus_kwargs)
        except (can.CanError, OSError, ValueError, ImportError, NotImplementedError) as exc:
            raise HardwareFault(f"cannot open CAN bus interface={self.interface!r} channel={self.channel!r} "
                                f"bitrate={self.bitrate}: {exc}") from exc
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="allegro-can", daemon=True)
        self._thread.start()
        return self

    def close(self, timeout_s: float = 1.0) -> None:
        """Zero torque, servo off, stop the position stream, stop the thread, shut the bus (idempotent)."""
        if self._bus is None:
            return
        with self._pd_lock:
            self._pd_on = False
            self.send_zero_torque()
            self.servo_off()
        self.set_periodic_read(0)
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout_s)
        self._thread = None
        try:
            self._bus.shutdown()
        except Exception as exc:  # noqa: BLE001 - best effort on shutdown
            self._record(f"bus shutdown: {exc}")
        self._bus = None

    def __enter__(self) -> "AllegroCAN":
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def is_open(self) -> bool:
        return self._bus is not None

    @property
    def thread_alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # ------------------------------------------------------------------ commands
    def _send(self, frame: CanFrame) -> bool:
        bus = self._bus
        if bus is None:
            return False
        try:
            with self._tx_lock:
                bus.send(frame.to_message(), timeout=0.01)
            self._n["tx"] += 1
            return True
        except Exception as exc:  # noqa: BLE001 - any send failure is a recorded error, never a crash
            self._n["tx_err"] += 1
            self._record(f"CAN send {frame.arbitration_id:#x} failed: {exc}")
            return False

    def servo_on(self) -> bool:
        """Send servo (system) on; returns False when the send failed (recorded in stats)."""
        return self._send(encode_servo(True, self.device_id))

    def servo_off(self) -> bool:
        """Send servo (system) off."""
        return self._send(encode_servo(False, self.device_id))

    def set_periodic_read(self, position_ms: int, imu_ms: int = 0, temperature_ms: int = 0) -> bool:
        """Ask the hand to stream positions every ``position_ms`` ms (0 stops)."""
        if position_ms:
            self.position_period_ms = int(position_ms)
        return self._send(encode_periodic_read(position_ms, imu_ms, temperature_ms, self.device_id))

    def send_zero_torque(self) -> bool:
        """Send the 4 torque frames with zero PWM."""
        ok = True
        for fr in encode_torques(np.zeros(N_JOINTS), self.device_id):
            ok = self._send(fr) and ok
        return ok

    def enable_pd(self, q_des_rad: np.ndarray) -> None:
        """Start the PD loop toward ``q_des_rad`` (16,) (clipped to limits) and arm the watchdog."""
        self.set_target(q_des_rad)
        self._armed_since = time.monotonic()
        self._pd_on = True

    def disable_pd(self, zero_torque: bool = True) -> None:
        """Stop sending PD torques (and send one zero-torque set after the last PD frames)."""
        with self._pd_lock:
            self._pd_on = False
            if zero_torque:
                self.send_zero_torque()

    @property
    def pd_enabled(self) -> bool:
        return self._pd_on

    def set_target(self, q_des_rad: np.ndarray) -> np.ndarray:
        """Set the (16,) PD target in rad; it is clipped to the joint limits. Returns what was set."""
        q = np.asarray(q_des_rad, dtype=np.float64).reshape(N_JOINTS)
        if not np.isfinite(q).all():
            raise ValueError("PD target contains NaN/inf")
        q = np.clip(q, self._lo, self._hi)
        self._target = q  # atomic reference swap; the PD thread reads the whole array
        return q.copy()

    @property
    def target_rad(self) -> np.ndarray:
        return self._target.copy()

    def add_guard(self, guard: Guard) -> None:
        """Register ``guard(now_monotonic_s, limit_s) -> reason | None`` (data older than ``limit_s``
        -> a reason), checked by the PD thread on every iteration while the PD loop is armed."""
        self._guards.append(guard)

    # ------------------------------------------------------------------ faults
    @property
    def fault(self) -> str | None:
        """The latched fault reason, or None."""
        return self._fault

    def trip(self, reason: str) -> None:
        """Latch a fault: stop the PD loop, send zero torque and servo off (callable from any thread)."""
        with self._pd_lock:
            if self._fault is not None:
                return
            self._pd_on = False
            self._fault = reason
            self.fault_time_s = time.monotonic()
            self._record(f"fault: {reason}")
            self.send_zero_torque()
            self.servo_off()
        self.fault_event.set()

    def clear_fault(self) -> None:
        """Forget a latched fault (the caller re-enables servo and PD)."""
        self._fault = None
        self.fault_time_s = None
        self.fault_event.clear()

    # ------------------------------------------------------------------ state
    def latest(self) -> JointState | None:
        """The latest complete joint state (or None before the first)."""
        return self._latest

    def data_age_s(self, now: float | None = None) -> float:
        """Seconds since the last complete position set (inf before the first)."""
        st = self._latest
        if st is None:
            return math.inf
        return (time.monotonic() if now is None else now) - st.time_s

    def wait_for_state(self, timeout_s: float, after_seq: int | None = None) -> JointState:
        """Block until a position set newer than ``after_seq`` (default: the current one) arrives.

        Raises HardwareFault after ``timeout_s`` naming the bus.
        """
        after = self._seq if after_seq is None else after_seq
        deadline = time.monotonic() + timeout_s
        with self._state_cv:
            while self._latest is None or self._latest.seq <= after:
                left = deadline - time.monotonic()
                if left <= 0 or not self.thread_alive:
                    raise HardwareFault(
                        f"no Allegro position data on CAN interface={self.interface!r} channel={self.channel!r} "
                        f"device_id={self.device_id} within {timeout_s:.2f} s (hand powered? bitrate {self.bitrate}?)")
                self._state_cv.wait(min(left, 0.05))
            return self._latest

    def cycles(self) -> list[PdCycle]:
        """The logged PD cycles (oldest first, up to ``log_cycles``)."""
        return list(self._cycles)

    def clear_log(self) -> None:
        self._cycles.clear()

    def stats(self) -> CanStats:
        ts = list(self._cycle_times)
        rate = (len(ts) - 1) / (ts[-1] - ts[0]) if len(ts) > 2 and ts[-1] > ts[0] else 0.0
        n = self._n
        return CanStats(n["rx"], n["sets"], n["bad"], n["unknown"], n["foreign"], n["tx"], n["tx_err"], n["pd"],
                        float(rate), self._last_error, self._fault)

    def _record(self, err: str) -> None:
        self._last_error = err
        self.errors.append(err)

    # ------------------------------------------------------------------ thread
    def _reset_set(self) -> None:
        self._set_counts = np.zeros(N_JOINTS, dtype=np.int64)
        self._set_mask = 0

    def _run(self) -> None:
        last_iter = time.monotonic()
        try:
            while not self._stop.is_set():
                bus = self._bus
                if bus is None:
                    break
                try:
                    msg = bus.recv(timeout=self.poll_s)
                except Exception as exc:  # noqa: BLE001 - a bus error is a fault, not a crash
                    self._n["bad"] += 1
                    self._record(f"CAN receive failed: {exc}")
                    if self._pd_on:
                        self.trip(f"CAN receive failed on {self.channel!r}: {exc}")
                    time.sleep(self.poll_s)
                    msg = None
                now = time.monotonic()
                if now - last_iter > self.STARVED_S:
                    # this thread itself did not run (host stall): data may be waiting unread in
                    # the receive queues, so give the receivers STARVED_S to drain before judging
                    self._judge_after = now + self.STARVED_S
                last_iter = now
                if msg is not None:
                    self._handle(msg, now)
                if self._pd_on:
                    # right after a stall the limit is relaxed (never beyond 2 x watchdog_s)
                    self._check_watchdog(now, self.watchdog_s if now >= self._judge_after else 2 * self.watchdog_s)
        except BaseException as exc:  # noqa: BLE001 - last line of defence: torque off
            self._record(f"PD thread died: {exc!r}")
            self.trip(f"PD thread died: {exc!r}")
            raise

    def _check_watchdog(self, now: float, limit_s: float) -> None:
        st = self._latest
        last = max(st.time_s if st is not None else -math.inf, self._armed_since)
        if now - last > limit_s:
            self.trip(f"joint data stale: none for {1e3 * (now - last):.0f} ms > {1e3 * limit_s:.0f} ms "
                      f"on CAN {self.channel!r}")
            return
        for g in self._guards:
            try:
                reason = g(now, limit_s)
            except Exception as exc:  # noqa: BLE001
                reason = f"guard failed: {exc!r}"
            if reason:
                self.trip(reason)
                return

    def _handle(self, msg, now: float) -> None:
        self._n["rx"] += 1
        if getattr(msg, "is_error_frame", False):
            self._n["bad"] += 1
            self._record("CAN error frame received")
            return
        try:
            rec = decode_message(msg)
        except UnknownFrameError as exc:
            self._n["unknown"] += 1
            self._record(str(exc))
            return
        except CanProtocolError as exc:
            self._n["bad"] += 1
            self._record(str(exc))
            return
        if rec.device_id != self.device_id:
            self._n["foreign"] += 1
            return
        if not isinstance(rec, FingerPosition):
            return  # servo/torque echoes from other hosts, info replies, ...
        f = rec.finger
        self._set_counts[4 * f:4 * f + 4] = rec.counts
        self._set_mask |= 1 << f
        if self._set_mask != 0x0F:
            return
        counts = self._set_counts.copy()
        self._reset_set()
        self._complete_set(counts, now, float(getattr(msg, "timestamp", 0.0) or 0.0))

    def _complete_set(self, counts: np.ndarray, now: float, bus_t: float) -> None:
        period = self.position_period_ms / 1000.0 if self.position_period_ms > 0 else 0.003
        prev_t = self._last_set_bus_t
        if prev_t is not None and bus_t > 0:
            dt = period * max(1, round((bus_t - prev_t) / period))
        else:
            dt = period
        self._last_set_bus_t = bus_t if bus_t > 0 else None
        q = counts * RAD_PER_COUNT
        # the gap in the stream, on the bus's clock where frames carry timestamps (a host that read
        # a backlog late saw no gap in the signal), else on ours
        gap_s = bus_t - prev_t if prev_t is not None and bus_t > 0 else (
            now - self._latest.time_s if self._latest is not None else math.inf)
        if self._latest is None or gap_s > 10 * period:
            self._filter.reset(q)  # first sample or a long gap: restart the filter at rest
        filt = self._filter.update(q, dt)
        self._n["sets"] += 1
        with self._state_cv:
            self._seq += 1
            st = JointState(self._seq, now, bus_t, q, filt.q_filt_rad, filt.dq_filt_rad_s)
            self._latest = st
            self._state_cv.notify_all()
        if not self._pd_on:
            return
        with self._pd_lock:
            if not self._pd_on or self._fault is not None:
                return
            q_des = self._target
            tau = pd_torque(q_des, filt.q_filt_rad, filt.dq_filt_rad_s, self._kp, self._kd, self._tau_lim)
            pwm = pwm_from_torque(tau, self._pwm_max)
            ok = True
            for fi in range(N_FINGERS):
                ok = self._send(encode_torque_pwm(fi, pwm[4 * fi:4 * fi + 4], self.device_id)) and ok
            self._n["pd"] += 1
            self._cycle_times.append(now)
            self._cycles.append(PdCycle(st.seq, now, dt, q, filt.q_filt_rad, filt.dq_filt_rad_s, q_des.copy(),
                                        tau, pwm))
        if not ok:
            self.trip(f"CAN torque send failed on {self.channel!r}: {self._last_error}")
