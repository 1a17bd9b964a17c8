"""`SumoSession`: one SUMO simulation with the project's pinned options (DESIGN.md §6).

libsumo by default (in-process, fast); traci on request, which is what sumo-gui needs.  Each step the
state of every vehicle is read into NumPy arrays (`VehicleStates`), in the world frame of DESIGN.md §4
(SUMO network coordinates; positions are front-bumper centres, as SUMO and NGSIM report them).

libsumo runs one simulation per process and a second `start` silently replaces the first
(sumo-notes §6).  So the first session of a process gets libsumo and every further one that is started
while it runs falls back, automatically, to a TraCI connection of its own (own label, own port, its own
`sumo` process): two environments of a `SyncVectorEnv`, gymnasium's `check_env` (which makes a second env
to test rendering) and stable-baselines3's `DummyVecEnv` all work in one process.  TraCI passes doubles
over the socket, so a TraCI session gives the same results as libsumo bit for bit (tested); it is slower
(~0.05 ms per call instead of ~0.005 ms).
"""

from __future__ import annotations

import contextlib
import io
import itertools
import math
import os
import shutil
import subprocess
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from ppuu.kinematics import DT
from ppuu.observation import CENTRE, FRONT, REAR, shift

STEP_LENGTH = DT
"""Simulation step [s] (NGSIM's 10 Hz): the kinematic model's Δt, defined once in ppuu.kinematics."""


@dataclass(frozen=True)
class VehicleCalls:
    """The per-vehicle calls of every step's hot loops, bound once per session.

    Under libsumo these are its compiled functions themselves (`libsumo._libsumo.vehicle_*`): each method
    of the `libsumo.vehicle` class is a Python wrapper that only forwards its arguments, and at ~150
    vehicles x 7 calls a step those wrapper frames were ~40 % of reading the states (0.86 -> 0.52 ms at
    168 vehicles, docs/performance.md).  Under TraCI they are the connection's methods.  Same arguments
    (all positional) and the same results either way."""

    move_to_xy: Callable
    """(vehID, edgeID, laneIndex, x, y, angle, keepRoute): `vehicle.moveToXY`."""
    set_previous_speed: Callable
    """(vehID, speed): `vehicle.setPreviousSpeed`."""
    position: Callable
    """(vehID) -> (x, y): `vehicle.getPosition`."""
    angle: Callable
    speed: Callable
    acceleration: Callable
    length: Callable
    width: Callable
    lane_id: Callable

    @staticmethod
    def of(sim) -> VehicleCalls:
        """The calls of a running libsumo module or TraCI connection `sim`."""
        core = getattr(sim, "_libsumo", None)
        names = ("moveToXY", "setPreviousSpeed", "getPosition", "getAngle", "getSpeed", "getAcceleration",
                 "getLength", "getWidth", "getLaneID")
        if core is not None and all(hasattr(core, "vehicle_" + n) for n in names):
            calls = [getattr(core, "vehicle_" + n) for n in names]
        else:  # TraCI, or a libsumo build without the flat functions
            calls = [getattr(sim.vehicle, n) for n in names]
        return VehicleCalls(*calls)


class SumoError(RuntimeError):
    """SUMO is missing, the network does not load, or a session is misused."""


_active_libsumo: SumoSession | None = None
_traci_labels = itertools.count()


@dataclass(frozen=True)
class VehicleStates:
    """Every vehicle on the network at one step; arrays share the order of `ids`.

    Positions are SUMO's (front-bumper centre, world frame, m); `heading` is the unit direction of travel.
    """

    ids: tuple[str, ...]
    front: np.ndarray
    """(n, 2) front-bumper centre [m]."""
    heading: np.ndarray
    """(n, 2) unit heading."""
    speed: np.ndarray
    """(n,) [m/s]."""
    accel: np.ndarray
    """(n,) SUMO's acceleration of the last step [m/s^2]."""
    length: np.ndarray
    """(n,) [m]."""
    width: np.ndarray
    """(n,) [m]."""
    lane_id: tuple[str, ...]
    """SUMO lane ids ("" when off the network)."""

    def __len__(self) -> int:
        return len(self.ids)

    @property
    def rear(self) -> np.ndarray:
        """(n, 2) rear-centre [m], the kinematic reference point."""
        return shift(self.front, self.heading, self.length, FRONT, REAR)

    @cached_property
    def centre(self) -> np.ndarray:
        """(n, 2) geometric centre [m]."""
        return shift(self.front, self.heading, self.length, FRONT, CENTRE)

    @staticmethod
    def empty() -> VehicleStates:
        z = np.zeros((0,))
        return VehicleStates((), np.zeros((0, 2)), np.zeros((0, 2)), z, z, z, z, ())


@dataclass(frozen=True)
class SumoConfig:
    """Options of one SUMO session beyond the pinned ones."""

    seed: int = 42
    """SUMO's --seed (driver imperfection, departure randomness)."""
    sublane_resolution: float | None = None
    """--lateral-resolution [m]; None disables the sublane model (5-8x faster, sumo-notes §3)."""
    lanechange_duration: float | None = 3.0
    """--lanechange.duration [s] for LC2013 (continuous lane changes); ignored with the sublane model."""
    car_follow_model: str = "Krauss"
    """SUMO's default car-following model for vehicles whose type names none (Krauss, IDM, EIDM, ...)."""
    extra_args: tuple[str, ...] = ()
    """Further command-line options, appended last."""


def parse_sumo_overrides(text: str, base: SumoConfig) -> SumoConfig:
    """`base` with 'name=value,...' overrides of its fields (not the seed, which the episode key owns).
    `InputError` (one line naming --sumo) for an unknown field or an unreadable value."""
    import dataclasses

    from cosim.errors import InputError

    fields = {f.name: f for f in dataclasses.fields(SumoConfig)}
    allowed = ", ".join(n for n in fields if n not in ("seed", "extra_args"))
    kw = {}
    for item in filter(None, (t.strip() for t in text.split(","))):
        name, sep, value = (p.strip() for p in item.partition("="))
        if not sep or name not in fields or name in ("seed", "extra_args"):
            raise InputError(f"--sumo {item!r}: expected name=value with name one of {allowed}")
        if name == "car_follow_model":
            if not value.isidentifier():
                raise InputError(f"--sumo {item!r}: expected a SUMO car-following model name "
                                 f"(Krauss, IDM, ...)")
            kw[name] = value
        elif value.lower() in ("", "none", "off"):
            kw[name] = None
        else:
            try:
                number = float(value)
            except ValueError:
                raise InputError(f"--sumo {item!r}: {value!r} is not a number") from None
            if not (math.isfinite(number) and number > 0):
                raise InputError(f"--sumo {item!r}: expected a finite number > 0 (or none)")
            kw[name] = number
    return dataclasses.replace(base, **kw)


def pinned_options(config: SumoConfig) -> list[str]:
    """The options every session uses (DESIGN.md §6)."""
    args = [
        "--step-length", str(STEP_LENGTH),
        "--seed", str(config.seed),
        "--time-to-teleport", "-1",
        "--collision.action", "warn",
        "--collision.mingap-factor", "0",
        "--collision.check-junctions", "true",
        "--no-step-log", "true",
        "--no-warnings", "true",
        "--duration-log.disable", "true",
        "--carfollow.model", config.car_follow_model,
    ]
    if config.sublane_resolution:
        args += ["--lateral-resolution", str(config.sublane_resolution)]
    elif config.lanechange_duration:
        args += ["--lanechange.duration", str(config.lanechange_duration)]
    return args + list(config.extra_args)


def sumo_binary(name: str = "sumo") -> str:
    """Absolute path of a SUMO binary (not the Python wrapper), or a clear error."""
    try:
        import sumolib
    except ImportError as exc:  # pragma: no cover - dependency of the project
        raise SumoError("sumolib is not installed: pip install eclipse-sumo sumolib") from exc
    path = sumolib.checkBinary(name)
    if not (os.path.isabs(path) and os.path.exists(path)) and shutil.which(path) is None:
        raise SumoError(f"SUMO binary {name!r} not found: install it with `pip install eclipse-sumo`")
    return path


def check_net_file(path: Path) -> None:
    """Fail clearly on a file that is not a SUMO network (libsumo crashes the process on one)."""
    import xml.etree.ElementTree as ET

    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise SumoError(f"{path}: not a valid SUMO network (XML error: {exc})") from exc
    if root.tag != "net" or root.find("edge") is None:
        raise SumoError(f"{path}: not a SUMO network (root <{root.tag}>, expected <net> with edges)")


class SumoSession:
    """One SUMO simulation.  Use as a context manager or call `start` / `close`.

    `sim` is the libsumo (or traci connection) module: `sim.vehicle`, `sim.simulation`, `sim.edge`, ...
    """

    def __init__(
        self,
        net_file: str | Path,
        *,
        config: SumoConfig = SumoConfig(),
        route_files: Sequence[str | Path] = (),
        additional_files: Sequence[str | Path] = (),
        backend: str = "libsumo",
        gui: bool = False,
    ) -> None:
        if gui and backend == "libsumo":
            backend = "traci"  # sumo-gui needs a socket connection
        if backend not in ("libsumo", "traci"):
            raise SumoError(f"unknown SUMO backend {backend!r} (expected 'libsumo' or 'traci')")
        self.net_file = Path(net_file)
        self.config = config
        self.route_files = tuple(Path(p) for p in route_files)
        self.additional_files = tuple(Path(p) for p in additional_files)
        self.backend = backend
        self.gui = gui
        self.sim = None
        self._calls: VehicleCalls | None = None
        self._proc: subprocess.Popen | None = None
        self._traci_label: str | None = None
        self.requested_backend = backend
        self.fell_back = False
        """True when libsumo was asked for but taken, so this session runs over TraCI."""

    # -- lifecycle --------------------------------------------------------------------------------

    def command(self) -> list[str]:
        """The SUMO command line (binary first)."""
        for f in (self.net_file, *self.route_files, *self.additional_files):
            if not f.is_file():
                raise SumoError(f"{f}: no such file")
        check_net_file(self.net_file)
        cmd = [sumo_binary("sumo-gui" if self.gui else "sumo"), "-n", str(self.net_file)]
        if self.route_files:
            cmd += ["-r", ",".join(str(p) for p in self.route_files)]
        if self.additional_files:
            cmd += ["-a", ",".join(str(p) for p in self.additional_files)]
        return cmd + pinned_options(self.config)

    def start(self) -> SumoSession:
        global _active_libsumo
        if self.sim is not None:
            raise SumoError("this session is already running")
        cmd = self.command()
        if self.backend == "libsumo" and _active_libsumo is not None:
            # libsumo is taken in this process: this session runs over TraCI (module docstring).
            self.backend = "traci"
            self.fell_back = True
        if self.backend == "libsumo":
            try:
                import libsumo
            except ImportError as exc:
                raise SumoError("libsumo is not installed: pip install libsumo") from exc
            try:
                libsumo.start(cmd)
            except Exception as exc:
                raise SumoError(f"SUMO failed to start on {self.net_file}: {exc}") from exc
            self.sim = libsumo
            _active_libsumo = self
        else:
            self._start_traci(cmd)
        return self

    def _start_traci(self, cmd: list[str]) -> None:
        import sumolib
        import traci

        port = sumolib.miscutils.getFreeSocketPort()
        label = f"cosim-{os.getpid()}-{next(_traci_labels)}"
        # Popen + connect avoids traci.start's 1 s sleep before its first retry (sumo-notes §6).
        self._proc = subprocess.Popen(
            [*cmd, "--remote-port", str(port)] + (["--start", "--quit-on-end"] if self.gui else []),
            stdout=subprocess.DEVNULL,
        )
        try:
            with contextlib.redirect_stdout(io.StringIO()):  # traci prints every retry
                traci.connect(port, proc=self._proc, label=label, waitBetweenRetries=0.01, numRetries=500)
        except Exception as exc:
            self._proc.kill()
            raise SumoError(f"SUMO failed to start on {self.net_file}: {exc}") from exc
        self._traci_label = label
        self.sim = traci.getConnection(label)

    def close(self) -> None:
        global _active_libsumo
        if self.sim is None:
            return
        try:
            self.sim.close()
        finally:
            if self.backend == "libsumo":
                _active_libsumo = None
            if self._proc is not None:
                self._proc.wait(timeout=10)
                self._proc = None
            self.sim = None
            self._calls = None
            if self.fell_back:  # a later start may find libsumo free again
                self.backend, self.fell_back = self.requested_backend, False

    def __enter__(self) -> SumoSession:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # -- stepping and state -----------------------------------------------------------------------

    def _require(self):
        if self.sim is None:
            raise SumoError("the SUMO session is not running (call start() first)")
        return self.sim

    def step(self) -> None:
        self._require().simulationStep()

    @property
    def time(self) -> float:
        """Simulation time [s]."""
        return float(self._require().simulation.getTime())

    @property
    def calls(self) -> VehicleCalls:
        """The hot per-vehicle calls of this running session (`VehicleCalls`)."""
        self._require()
        if self._calls is None:
            self._calls = VehicleCalls.of(self.sim)
        return self._calls

    def read_state(self, ids: Sequence[str] | None = None,
                   sizes: Mapping[str, tuple[float, float]] | None = None) -> VehicleStates:
        """Positions, headings, speeds and sizes of the given (default: all) vehicles.  `sizes`: the
        (length, width) [m] the caller set on its vehicles (`setLength`, `setWidth`), which SUMO returns
        unchanged; a vehicle missing from it is asked."""
        calls = self.calls
        ids = tuple(self.sim.vehicle.getIDList()) if ids is None else tuple(ids)
        n = len(ids)
        if n == 0:
            return VehicleStates.empty()
        # One call per vehicle and quantity in list comprehensions: the cheapest loop over libsumo.
        front = np.array([calls.position(v) for v in ids], dtype=np.float64).reshape(n, 2)
        angle = np.array([calls.angle(v) for v in ids], dtype=np.float64)
        speed = np.array([calls.speed(v) for v in ids], dtype=np.float64)
        accel = np.array([calls.acceleration(v) for v in ids], dtype=np.float64)
        if sizes is None:
            sizes = {}
        size = np.array([sizes[v] if v in sizes else (calls.length(v), calls.width(v)) for v in ids],
                        dtype=np.float64).reshape(n, 2)
        lanes = tuple([calls.lane_id(v) for v in ids])
        return VehicleStates(ids, front, heading_from_angle(angle), speed, accel, size[:, 0].copy(),
                             size[:, 1].copy(), lanes)

    def collisions(self) -> list[tuple[str, str]]:
        """SUMO's (collider, victim) pairs of the last step (a cross-check of our own test)."""
        return [(c.collider, c.victim) for c in self._require().simulation.getCollisions()]


def sumo_angle(heading: np.ndarray) -> np.ndarray | float:
    """SUMO angle [deg clockwise from north] of unit heading(s) (..., 2): 90 - atan2(u_y, u_x)."""
    h = np.asarray(heading, dtype=float)
    out = (90.0 - np.degrees(np.arctan2(h[..., 1], h[..., 0]))) % 360.0
    return float(out) if out.ndim == 0 else out


def heading_from_angle(angle_deg: np.ndarray) -> np.ndarray:
    """Unit heading(s) (..., 2) of SUMO angle(s) [deg clockwise from north]."""
    theta = np.deg2rad(90.0 - np.asarray(angle_deg, dtype=float))
    return np.stack([np.cos(theta), np.sin(theta)], axis=-1)

