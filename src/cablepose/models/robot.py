"""Robot description: geometry, inertia and default sensor noise of an n-cable UACDPR.

Robot files are TOML (see ``data/robots/irma_4cable.toml``). Loading validates every field and
every error names the file, the field and the cable. Inside the package everything is SI and
radians; degrees appear only in file fields whose name ends in ``_deg``.
"""

from __future__ import annotations

from cablepose.errors import RobotFileError  # noqa: F401 - re-exported
from cablepose.files import read_toml

import functools
import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

__all__ = ["Robot", "RobotFileError", "load_robot", "default_robot_path", "CONTROLLABLE", "CABLE_MODELS",
           "CONFIGURATIONS", "default_controlled", "anchor_frame"]

CONTROLLABLE = ("x", "y", "z", "roll", "pitch", "yaw")
#: Cable models: a swivel pulley (paper eqs. 1-3, measured swivel angle) or a plain anchor
#: (straight cable from a fixed exit point, no swivel measurement).
CABLE_MODELS = ("swivel_pulley", "anchor")
#: suspended: gravity keeps the cables taut (every exit point above the platform);
#: fully_constrained: cables pull from all sides, the tensions are a distribution inside limits.
CONFIGURATIONS = ("suspended", "fully_constrained")


def default_controlled(n: int) -> tuple[str, ...]:
    """The controlled coordinates of an n-cable robot when its file does not name them: x, y, z
    (n = 3), x, y, z, yaw (n = 4), x, y, z, roll, yaw (n = 5), all six (n >= 6)."""
    return {1: ("z",), 2: ("x", "z"), 3: ("x", "y", "z"), 4: ("x", "y", "z", "yaw"),
            5: ("x", "y", "z", "roll", "yaw")}.get(n, CONTROLLABLE)


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


#: The ``[dynamics]`` keys of the swivel-stiction rule of the smoothers' dynamics solve and their
#: defaults (SPEC section 10: swivel residuals 2-4x larger below about 30 N; white residuals give a
#: lag-1 autocorrelation of 0 +- 1 / sqrt(pairs); measured on the quasi-static path: 0.87 / 0.81
#: with ``realistic`` errors, 0.005 / -0.006 with Gaussian ones; docs/physics.md)
STICTION_DEFAULTS = {"stiction_tension_n": 30.0, "stiction_autocorrelation": 0.5, "stiction_min_pairs": 50,
                     "stiction_std_scale": 30.0}


@dataclass(frozen=True, eq=False)
class Robot:
    """An n-cable robot with swivel pulleys (paper section 2, Tables 1-3).

    Arrays are stacked over cables (leading axis n) and read-only.
    ``pulley_axes_world[i]`` has rows x_i, y_i, z_i (z_i is the swivel axis).
    """

    name: str
    entry_points_m: np.ndarray  # d_i, (n, 3), world frame
    pulley_axes_world: np.ndarray  # (n, 3, 3), rows x_i, y_i, z_i
    radii_m: np.ndarray  # r_i, (n,)
    attachments_m: np.ndarray  # a'_i, (n, 3), platform frame
    mass_kg: float
    center_of_mass_m: np.ndarray  # r_G, (3,), platform frame
    inertia_kg_m2: np.ndarray  # (3, 3), platform frame
    length_std_m: np.ndarray  # (n,)
    swivel_std_rad: np.ndarray  # (n,)
    attitude_std_rad: np.ndarray  # (3,) roll, pitch, yaw
    controlled_coordinates: tuple[str, ...] = ("x", "y", "z", "yaw")
    tension_min_n: float = 10.0
    tension_max_n: float = 200.0
    source: str = "<memory>"
    #: (2, 3) [min; max] box of the platform origin (m, world), ``[workspace]`` in the file;
    #: None: the default from the geometry (``cablepose.solvers.plausibility.default_workspace_box``).
    workspace_box_m: np.ndarray | None = None
    #: Dynamics (optional ``[dynamics]`` table; None: the defaults of ``cablepose.sim.dynamics``):
    #: axial stiffness EA (N) and strain-rate damping C (N s) per cable (k = EA / l0, c = C / l0),
    #: and linear viscous damping of the platform (N s/m on the centre-of-mass velocity, N m s on
    #: the angular velocity). The inertia is about the centre of mass.
    axial_stiffness_n: np.ndarray | None = None
    axial_damping_n_s: np.ndarray | None = None
    linear_damping_n_s_per_m: float | None = None
    angular_damping_n_m_s: float | None = None
    #: (3,) roll, pitch, yaw: the level of the AHRS's error that does not average out over many
    #: readings (a bias, a drift: an AHRS reports a fused filter's estimate, whose errors are
    #: time-correlated), ``attitude_bias_std_deg`` in ``[sensors]``. None: the attitude std itself
    #: (every part of the AHRS error may be slow). Used by the smoothers' std (systematic term).
    attitude_bias_std_rad: np.ndarray | None = None
    #: The 1-sigma uncertainty (s) of the AHRS stream's latency against the encoders while no
    #: calibration has estimated it (``attitude_latency_std_ms`` in ``[sensors]``; default 0): the
    #: smoothers' std then includes attitude rate x this latency (issue 18 item 6). The pipeline
    #: replaces it by the applied calibration's std when one estimated ``imu_delay``.
    attitude_latency_std_s: float = 0.0
    #: Physics factors (issue 21; ``cablepose.models.statics``). ``[platform]``: the 1-sigma
    #: uncertainty of the mass (kg) and of the centre of mass (m, isotropic, EE frame).
    #: ``[statics]``: the declared model-error level of the equilibrium (cable mass, pulley
    #: friction, geometry errors) as a force (N) and a moment (N m) std, and the tension below which
    #: a measured cable counts as slack (N).
    mass_std_kg: float = 0.0
    center_of_mass_std_m: float = 0.0
    #: 1-sigma uncertainty of each diagonal entry of ``inertia_kg_m2`` (kg m^2), for the dynamics
    #: factor of the smoothers (``cablepose.models.dynamics``; ``[platform] inertia_std_kg_m2``)
    inertia_std_kg_m2: float = 0.0
    statics_force_std_n: float = 0.5
    statics_moment_std_nm: float = 0.05
    slack_tension_n: float = 1.0
    #: per cable, one of :data:`CABLE_MODELS` (default: every cable a swivel pulley). An anchor
    #: is stored as a zero-radius pulley with a frame chosen by the loader (x_i towards the
    #: workspace centre): eq. 3 then reduces to l_i = ||a_i - d_i|| exactly (SPEC section 2), and
    #: its swivel channel is no sensor (:attr:`swivel_cables`).
    cable_models: tuple[str, ...] | None = None
    #: one of :data:`CONFIGURATIONS`
    configuration: str = "suspended"
    #: The load-cell stream of the measured tensions (``[tensions]``, issue 21;
    #: ``cablepose.models.tension_balance``): the 1-sigma of one reading per cable (N; None: the
    #: table is absent, the default :data:`DEFAULT_TENSION_STD_N`), the bandwidth of the
    #: first-order load-cell filter (Hz; 0: unfiltered), the stream's transport delay behind the
    #: encoders (s) and a constant offset per cable (N; reading = tension + offset).
    tension_std_n: np.ndarray | None = None
    tension_filter_hz: float = 0.0
    tension_delay_s: float = 0.0
    tension_offsets_n: np.ndarray | None = None
    #: Swivels held by pulley friction, for the smoothers' dynamics solve (``[dynamics]``
    #: ``stiction_*`` keys, defaults :data:`STICTION_DEFAULTS`): a cable whose least-squares
    #: tension is below ``stiction_tension_n`` (N) and whose swivel residuals there have a lag-1
    #: autocorrelation above ``stiction_autocorrelation`` on at least ``stiction_min_pairs``
    #: consecutive pairs has those readings' std times ``stiction_std_scale`` (1: never widened)
    stiction_tension_n: float = STICTION_DEFAULTS["stiction_tension_n"]
    stiction_autocorrelation: float = STICTION_DEFAULTS["stiction_autocorrelation"]
    stiction_min_pairs: int = STICTION_DEFAULTS["stiction_min_pairs"]
    stiction_std_scale: float = STICTION_DEFAULTS["stiction_std_scale"]

    @property
    def n_cables(self) -> int:
        return int(self.entry_points_m.shape[0])

    @property
    def n_channels(self) -> int:
        """Measurement channels: n lengths, n swivel angles, roll, pitch, yaw."""
        return 2 * self.n_cables + 3

    @functools.cached_property
    def channel_names(self) -> tuple[str, ...]:
        n = self.n_cables
        return (
            tuple(f"l{i + 1}" for i in range(n))
            + tuple(f"sigma{i + 1}" for i in range(n))
            + ("roll", "pitch", "yaw")
        )

    @functools.cached_property
    def angle_channels(self) -> np.ndarray:
        """Boolean mask of channels that are angles (their residuals are wrapped)."""
        n = self.n_cables
        mask = np.ones(2 * n + 3, dtype=bool)
        mask[:n] = False
        mask.setflags(write=False)
        return mask

    @functools.cached_property
    def channel_std(self) -> np.ndarray:
        """Standard deviation of every channel, in channel order (m and rad; Table 3)."""
        return _frozen(np.concatenate([self.length_std_m, self.swivel_std_rad, self.attitude_std_rad]))

    @functools.cached_property
    def channel_bias_std(self) -> np.ndarray:
        """Declared level of the errors that do not average out, in channel order (m and rad):
        zero for the encoders (their systematic level is measured from the residuals), the
        AHRS's :attr:`attitude_bias_std_rad` (default its std) for roll, pitch and yaw."""
        n = self.n_cables
        att = self.attitude_std_rad if self.attitude_bias_std_rad is None else self.attitude_bias_std_rad
        return _frozen(np.concatenate([np.zeros(2 * n), np.asarray(att, dtype=float)]))

    @functools.cached_property
    def swivel_cables(self) -> np.ndarray:
        """(n,) bool: cables with a swivel pulley (their swivel angle is measurable)."""
        models = self.cable_models or ("swivel_pulley",) * self.n_cables
        out = np.array([m == "swivel_pulley" for m in models], dtype=bool)
        out.setflags(write=False)
        return out

    @property
    def has_swivels(self) -> bool:
        """True when at least one cable has a swivel pulley (sensor letter ``s`` applies)."""
        return bool(self.swivel_cables.any())

    @property
    def suspended(self) -> bool:
        return self.configuration == "suspended"

    def channel_slices(self) -> dict[str, slice]:
        """Channel index ranges of the three sensor types: l (lengths), s (swivel), i (IMU)."""
        n = self.n_cables
        return {"l": slice(0, n), "s": slice(n, 2 * n), "i": slice(2 * n, 2 * n + 3)}


def default_robot_path() -> Path:
    """The shipped IRMA L@B 4-cable prototype file."""
    return Path(str(resources.files("cablepose.data").joinpath("robots/irma_4cable.toml")))


def _vector(where: str, value, size: int) -> np.ndarray:
    if not isinstance(value, (list, tuple)) or len(value) != size:
        raise RobotFileError(f"{where}: expected a list of {size} numbers, got {value!r}")
    try:
        arr = np.array([float(v) for v in value], dtype=float)
    except (TypeError, ValueError):
        raise RobotFileError(f"{where}: expected numbers, got {value!r}") from None
    if not np.all(np.isfinite(arr)):
        raise RobotFileError(f"{where}: every number must be finite, got {value!r}")
    return arr


def _scalar(where: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise RobotFileError(f"{where}: expected a number, got {value!r}")
    if not math.isfinite(value):
        raise RobotFileError(f"{where}: must be finite, got {value!r}")
    return float(value)


#: The keys a robot file may hold, per table (anything else is refused with a "did you mean").
KNOWN_KEYS = {
    "": ("name", "configuration", "controlled_coordinates", "platform", "statics", "workspace", "cables", "sensors",
         "dynamics", "tensions"),
    "platform": ("mass_kg", "center_of_mass_m", "inertia_kg_m2", "mass_std_kg", "center_of_mass_std_m",
                 "inertia_std_kg_m2"),
    "statics": ("tension_min_n", "tension_max_n", "model_force_std_n", "model_moment_std_nm", "slack_tension_n"),
    "workspace": ("box_min_m", "box_max_m"),
    "cables": ("model", "entry_point_m", "pulley_x", "pulley_y", "pulley_z", "radius_m", "attachment_m"),
    "sensors": ("length_std_m", "swivel_std_deg", "roll_std_deg", "pitch_std_deg", "yaw_std_deg",
                "attitude_bias_std_deg", "attitude_latency_std_ms"),
    "dynamics": ("axial_stiffness_n", "axial_damping_n_s", "linear_damping_n_s_per_m", "angular_damping_n_m_s",
                 "stiction_tension_n", "stiction_autocorrelation", "stiction_min_pairs", "stiction_std_scale"),
    "tensions": ("std_n", "filter_hz", "delay_s", "offsets_n"),
}

#: 1-sigma of a load-cell reading (N) when the robot file has no ``[tensions] std_n``.
DEFAULT_TENSION_STD_N = 1.0


def _stiction_keys(dyn: dict, where: str) -> dict:
    """The ``[dynamics]`` ``stiction_*`` keys present in ``dyn``, checked (each error names its key)."""
    out = {}
    for key in STICTION_DEFAULTS:
        if key not in dyn:
            continue
        v = dyn[key]
        if key == "stiction_min_pairs":
            if isinstance(v, bool) or not isinstance(v, int) or v < 2:
                raise RobotFileError(f"{where}.{key}: expected a whole number of pairs >= 2, got {v!r}")
            out[key] = int(v)
            continue
        v = _scalar(f"{where}.{key}", v)
        if key == "stiction_tension_n" and v < 0:
            raise RobotFileError(f"{where}.{key}: a tension in N, must be >= 0, got {v}")
        if key == "stiction_autocorrelation" and not 0.0 <= v <= 1.0:
            raise RobotFileError(f"{where}.{key}: a lag-1 autocorrelation from 0 to 1, got {v}")
        if key == "stiction_std_scale" and v < 1.0:
            raise RobotFileError(f"{where}.{key}: a std factor >= 1 (1: never widened), got {v}")
        out[key] = v
    return out


def unknown_key_message(key: str, known) -> str:
    """``'key' is not a known field`` with difflib's closest known one, if any."""
    import difflib

    close = difflib.get_close_matches(str(key), list(known), n=1, cutoff=0.6)
    hint = f"; did you mean '{close[0]}'?" if close else f"; known: {', '.join(known)}"
    return f"unknown field '{key}'{hint}"


def _check_keys(table: dict, known, where: str) -> None:
    for key in table:
        if key not in known:
            raise RobotFileError(f"{where}: {unknown_key_message(key, known)}")


def _table(doc: dict, key: str, where: str, required: bool):
    """Sub-table ``key`` of ``doc`` (a dict), checked for unknown keys; {} when optional and absent."""
    if key not in doc:
        if required:
            raise RobotFileError(f"{where}: missing table [{key}]")
        return {}
    value = doc[key]
    if not isinstance(value, dict):
        raise RobotFileError(f"{where}: [{key}] must be a table, got {type(value).__name__} {value!r:.40}")
    _check_keys(value, KNOWN_KEYS[key], f"{where}: [{key}]")
    return value


def _require(table: dict, key: str, where: str):
    if key not in table:
        raise RobotFileError(f"{where}: missing field '{key}'")
    return table[key]


def _per_cable(where: str, value, n: int) -> np.ndarray:
    if not isinstance(value, (list, tuple)):
        raise RobotFileError(f"{where}: expected one number per cable ({n}), got {value!r}")
    if len(value) != n:
        raise RobotFileError(f"{where}: expected one entry per cable ({n} cables), got {len(value)}")
    out = np.empty(n)
    for i, v in enumerate(value):
        out[i] = _scalar(f"{where}[{i}] (cable {i + 1})", v)
    return out


def anchor_frame(entry_point_m, center_m) -> np.ndarray:
    """Rows x, y, z of the frame an anchor cable is computed in (a zero-radius pulley, eq. 3
    reduces to l = ||a - d||): x towards ``center_m`` (the cable's usual direction, so rho_u =
    |rho| there and the model stays valid wherever the cable is not along z), z horizontal
    across it (or along world x when x is vertical), y = z cross x."""
    x = np.asarray(center_m, dtype=float) - np.asarray(entry_point_m, dtype=float)
    if np.linalg.norm(x) < 1e-9:
        x = np.array([0.0, 0.0, -1.0])
    x = x / np.linalg.norm(x)
    z = np.cross(x, [0.0, 0.0, 1.0])
    if np.linalg.norm(z) < 1e-6:
        z = np.cross(x, [1.0, 0.0, 0.0])
    z = z / np.linalg.norm(z)
    return np.stack([x, np.cross(z, x), z])


def robot_from_dict(doc: dict, source: str = "<memory>") -> Robot:
    """Build and validate a :class:`Robot` from a parsed robot-file document."""
    if not isinstance(doc, dict):
        raise RobotFileError(f"{source}: expected a TOML document of tables")
    _check_keys(doc, KNOWN_KEYS[""], source)
    name = str(doc.get("name", Path(source).stem))
    cables = _require(doc, "cables", source)
    if not isinstance(cables, list) or not cables:
        raise RobotFileError(f"{source}: 'cables' must be a non-empty array of tables ([[cables]])")
    n = len(cables)
    d, axes, radii, att, models = [], [], [], [], []
    for i, cable in enumerate(cables):
        where = f"{source}: cables[{i}] (cable {i + 1})"
        if not isinstance(cable, dict):
            raise RobotFileError(f"{where}: expected a table")
        _check_keys(cable, KNOWN_KEYS["cables"], where)
        model = cable.get("model", "swivel_pulley")
        if model not in CABLE_MODELS:
            raise RobotFileError(f"{where}.model: expected one of {list(CABLE_MODELS)}, got {model!r}")
        models.append(model)
        d.append(_vector(f"{where}.entry_point_m", _require(cable, "entry_point_m", where), 3))
        att.append(_vector(f"{where}.attachment_m", _require(cable, "attachment_m", where), 3))
        if model == "anchor":
            extra = sorted(k for k in cable if k.startswith("pulley_") or k == "radius_m")
            if extra:
                raise RobotFileError(f"{where}: an anchor cable has no pulley; remove {extra} or set "
                                     f"model = \"swivel_pulley\"")
            axes.append(None)  # chosen below, once the workspace is known
            radii.append(0.0)
            continue
        frame = np.stack(
            [_vector(f"{where}.pulley_{ax}", _require(cable, f"pulley_{ax}", where), 3) for ax in "xyz"]
        )
        for ax, row in zip("xyz", frame):
            if abs(np.linalg.norm(row) - 1.0) > 1e-9:
                raise RobotFileError(f"{where}.pulley_{ax}: not a unit vector (norm {np.linalg.norm(row):.6g})")
        gram = frame @ frame.T
        if np.max(np.abs(gram - np.eye(3))) > 1e-9:
            raise RobotFileError(f"{where}: pulley_x, pulley_y, pulley_z are not orthonormal")
        if np.linalg.det(frame) < 0:
            raise RobotFileError(f"{where}: pulley frame is left-handed (pulley_x x pulley_y must equal pulley_z)")
        axes.append(frame)
        r = _scalar(f"{where}.radius_m", _require(cable, "radius_m", where))
        if r < 0:
            raise RobotFileError(f"{where}.radius_m: must be >= 0, got {r}")
        radii.append(r)
    for j in range(n):
        for i in range(j):
            if np.allclose(d[i], d[j], atol=1e-9) and np.allclose(att[i], att[j], atol=1e-9):
                raise RobotFileError(f"{source}: cables[{j}] (cable {j + 1}): duplicates cable {i + 1} (same "
                                     f"entry_point_m and attachment_m)")
    configuration = doc.get("configuration", "suspended")
    if configuration not in CONFIGURATIONS:
        raise RobotFileError(f"{source}: configuration: expected one of {list(CONFIGURATIONS)}, got {configuration!r}")

    platform = _table(doc, "platform", source, required=True)
    pw = f"{source}: platform"
    mass = _scalar(f"{pw}.mass_kg", _require(platform, "mass_kg", pw))
    if mass <= 0:
        raise RobotFileError(f"{pw}.mass_kg: must be > 0, got {mass}")
    com = _vector(f"{pw}.center_of_mass_m", _require(platform, "center_of_mass_m", pw), 3)
    physics = {}
    for table, tw, key in (
        (platform, pw, "mass_std_kg"), (platform, pw, "center_of_mass_std_m"), (platform, pw, "inertia_std_kg_m2"),
        (doc.get("statics", {}), f"{source}: statics", "model_force_std_n"),
        (doc.get("statics", {}), f"{source}: statics", "model_moment_std_nm"),
        (doc.get("statics", {}), f"{source}: statics", "slack_tension_n"),
    ):
        if isinstance(table, dict) and key in table:
            v = _scalar(f"{tw}.{key}", table[key])
            positive = key.startswith("model_")
            if v <= 0 if positive else v < 0:
                raise RobotFileError(f"{tw}.{key}: must be {'> 0' if positive else '>= 0'}, got {v}")
            physics[{"model_force_std_n": "statics_force_std_n",
                     "model_moment_std_nm": "statics_moment_std_nm"}.get(key, key)] = v
    inertia_rows = _require(platform, "inertia_kg_m2", pw)
    if not isinstance(inertia_rows, list) or len(inertia_rows) != 3:
        raise RobotFileError(f"{pw}.inertia_kg_m2: expected a 3x3 matrix (3 lists of 3 numbers)")
    inertia = np.stack([_vector(f"{pw}.inertia_kg_m2[{k}]", row, 3) for k, row in enumerate(inertia_rows)])
    if np.max(np.abs(inertia - inertia.T)) > 1e-12:
        raise RobotFileError(f"{pw}.inertia_kg_m2: must be symmetric")

    sensors = _table(doc, "sensors", source, required=True)
    sw = f"{source}: sensors"
    length_std = _per_cable(f"{sw}.length_std_m", _require(sensors, "length_std_m", sw), n)
    if "swivel_std_deg" in sensors or "swivel_pulley" in models:
        swivel_std = np.deg2rad(_per_cable(f"{sw}.swivel_std_deg", _require(sensors, "swivel_std_deg", sw), n))
    else:  # no pulley, no swivel sensor: a placeholder that no estimator uses
        swivel_std = np.deg2rad(np.ones(n))
    att_std = np.deg2rad(
        [_scalar(f"{sw}.{k}", _require(sensors, k, sw)) for k in ("roll_std_deg", "pitch_std_deg", "yaw_std_deg")]
    )
    for field, values in (("length_std_m", length_std), ("swivel_std_deg", swivel_std), ("roll/pitch/yaw_std_deg", att_std)):
        bad = np.flatnonzero(values <= 0)
        if bad.size:
            raise RobotFileError(f"{sw}.{field}: standard deviations must be > 0 (entry {bad[0]})")
    att_bias = None
    if "attitude_bias_std_deg" in sensors:
        v = _vector(f"{sw}.attitude_bias_std_deg", sensors["attitude_bias_std_deg"], 3)
        if np.any(v < 0):
            raise RobotFileError(f"{sw}.attitude_bias_std_deg: [roll, pitch, yaw] levels must be >= 0, got {list(v)}")
        att_bias = _frozen(np.deg2rad(v))
    att_latency = 0.0
    if "attitude_latency_std_ms" in sensors:
        v = sensors["attitude_latency_std_ms"]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (0.0 <= float(v) <= 1000.0):
            raise RobotFileError(f"{sw}.attitude_latency_std_ms: a latency std in ms from 0 to 1000, got {v!r}")
        att_latency = float(v) / 1000.0

    controlled = doc.get("controlled_coordinates", default_controlled(n))
    if not isinstance(controlled, (list, tuple)) or not all(isinstance(c, str) for c in controlled):
        raise RobotFileError(f"{source}: controlled_coordinates: expected a list of names from {CONTROLLABLE}, "
                             f"got {controlled!r:.60}")
    controlled = tuple(controlled)
    unknown = [c for c in controlled if c not in CONTROLLABLE]
    if unknown or len(set(controlled)) != len(controlled):
        raise RobotFileError(
            f"{source}: controlled_coordinates: expected distinct names from {CONTROLLABLE}, got {list(controlled)}"
        )
    if len(controlled) != min(n, 6):
        raise RobotFileError(
            f"{source}: controlled_coordinates: an n-cable robot controls n coordinates, at most 6 ({min(n, 6)}), "
            f"got {len(controlled)}"
        )
    statics = _table(doc, "statics", source, required=False)
    tmin = _scalar(f"{source}: statics.tension_min_n", statics.get("tension_min_n", 10.0))
    tmax = _scalar(f"{source}: statics.tension_max_n", statics.get("tension_max_n", 200.0))
    if not 0 <= tmin < tmax:
        raise RobotFileError(f"{source}: statics: need 0 <= tension_min_n < tension_max_n, got {tmin}, {tmax}")

    workspace = _table(doc, "workspace", source, required=False) if "workspace" in doc else None
    box = None
    if workspace is not None:
        ww = f"{source}: workspace"
        lo = _vector(f"{ww}.box_min_m", _require(workspace, "box_min_m", ww), 3)
        hi = _vector(f"{ww}.box_max_m", _require(workspace, "box_max_m", ww), 3)
        if not np.all(lo < hi):
            raise RobotFileError(f"{ww}: box_min_m must be below box_max_m on every axis, got {list(lo)}, {list(hi)}")
        box = _frozen(np.stack([lo, hi]))
        for i in range(n):
            if np.all(d[i] > lo + 1e-9) & np.all(d[i] < hi - 1e-9):
                raise RobotFileError(f"{source}: cables[{i}] (cable {i + 1}).entry_point_m: {list(d[i])} lies inside "
                                     f"the workspace box (workspace.box_min_m {list(lo)}, box_max_m {list(hi)})")
    center = box.mean(axis=0) if box is not None else np.mean(d, axis=0)
    for i in range(n):
        if axes[i] is None:
            axes[i] = anchor_frame(d[i], center)

    dyn = _table(doc, "dynamics", source, required=False)
    dw = f"{source}: dynamics"
    dyn_fields = {}
    for key, positive in (("axial_stiffness_n", True), ("axial_damping_n_s", False)):
        if key in dyn:
            v = _per_cable(f"{dw}.{key}", dyn[key], n)
            bad = np.flatnonzero(v <= 0 if positive else v < 0)
            if bad.size:
                raise RobotFileError(f"{dw}.{key}[{bad[0]}] (cable {bad[0] + 1}): must be {'> 0' if positive else '>= 0'}")
            dyn_fields[key] = _frozen(v)
    for key in ("linear_damping_n_s_per_m", "angular_damping_n_m_s"):
        if key in dyn:
            v = _scalar(f"{dw}.{key}", dyn[key])
            if v < 0:
                raise RobotFileError(f"{dw}.{key}: must be >= 0, got {v}")
            dyn_fields[key] = v
    dyn_fields.update(_stiction_keys(dyn, dw))

    ten_fields = _tension_table(doc, source, n)

    if "slack_tension_n" not in physics:
        # half the robot's lower tension limit: a slack snap of 10-30 ms reaches a load cell
        # smeared over its sample interval and filter, so a 1 N threshold misses half of them;
        # higher, the readings of taut cables are dropped (docs/physics.md, measured)
        physics["slack_tension_n"] = 0.5 * tmin if tmin > 0 else 1.0
    return Robot(
        **dyn_fields,
        **ten_fields,
        **physics,
        name=name,
        entry_points_m=_frozen(np.stack(d)),
        pulley_axes_world=_frozen(np.stack(axes)),
        radii_m=_frozen(radii),
        attachments_m=_frozen(np.stack(att)),
        mass_kg=mass,
        center_of_mass_m=_frozen(com),
        inertia_kg_m2=_frozen(inertia),
        length_std_m=_frozen(length_std),
        swivel_std_rad=_frozen(swivel_std),
        attitude_std_rad=_frozen(att_std),
        controlled_coordinates=controlled,
        tension_min_n=tmin,
        tension_max_n=tmax,
        source=source,
        workspace_box_m=box,
        attitude_bias_std_rad=att_bias,
        attitude_latency_std_s=att_latency,
        cable_models=tuple(models),
        configuration=configuration,
    )


def _tension_table(doc: dict, source: str, n: int) -> dict:
    """The ``[tensions]`` table (the load-cell stream; optional): std_n (scalar or one per
    cable, > 0), filter_hz (>= 0, 0: unfiltered), delay_s (0-1 s), offsets_n (one per cable)."""
    tab = _table(doc, "tensions", source, required=False)
    tw = f"{source}: tensions"
    out: dict = {}
    if "std_n" in tab:
        v = tab["std_n"]
        std = (np.full(n, _scalar(f"{tw}.std_n", v)) if not isinstance(v, (list, tuple))
               else _per_cable(f"{tw}.std_n", v, n))
        bad = np.flatnonzero(std <= 0)
        if bad.size:
            raise RobotFileError(f"{tw}.std_n[{bad[0]}] (cable {bad[0] + 1}): a reading std must be > 0 N, "
                                 f"got {std[bad[0]]:g}")
        out["tension_std_n"] = _frozen(std)
    if "filter_hz" in tab:
        v = _scalar(f"{tw}.filter_hz", tab["filter_hz"])
        if v < 0:
            raise RobotFileError(f"{tw}.filter_hz: the load-cell filter's bandwidth must be >= 0 Hz (0: none), "
                                 f"got {v:g}")
        out["tension_filter_hz"] = v
    if "delay_s" in tab:
        v = _scalar(f"{tw}.delay_s", tab["delay_s"])
        if not 0.0 <= v <= 1.0:
            raise RobotFileError(f"{tw}.delay_s: the tension stream's delay must be within 0-1 s, got {v:g}")
        out["tension_delay_s"] = v
    if "offsets_n" in tab:
        out["tension_offsets_n"] = _frozen(_per_cable(f"{tw}.offsets_n", tab["offsets_n"], n))
    return out


def load_robot(path: str | Path | None = None) -> Robot:
    """Load and validate a robot TOML file (default: the shipped 4-cable prototype)."""
    path = Path(path) if path is not None else default_robot_path()
    doc = read_toml(path, f"robot file {path}", RobotFileError)
    return robot_from_dict(doc, source=str(path))
