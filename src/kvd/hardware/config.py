"""The validated bench configuration file (``bench.yaml``): robot, console, camera, limits, calibration."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from kvd.hardware.camera import BenchCameraConfig
from kvd.hardware.console import ConsoleConfig
from kvd.hardware.robot import RobotConfig
from kvd.platform import Calibration
from kvd.robot import ActionLimits, MotorConfig

DRIVERS = ("robot", "console")
BRANCHES = ("LSA", "LCA", "BCA")


@dataclass(frozen=True)
class CalibrationConfig:
    """Camera calibration of the bench (``kvd bench calibrate scale`` measures mm_per_px).

    Attributes:
        mm_per_px: Size of one pixel on the phantom plane.
        origin_mm: Plane coordinates (x, y) of the top-left image corner.
        width_px: Frame width the calibration belongs to.
        height_px: Frame height.
    """

    mm_per_px: float = 0.1
    origin_mm: tuple[float, float] = (0.0, 0.0)
    width_px: int = 2448
    height_px: int = 2048

    def __post_init__(self) -> None:
        if not (math.isfinite(self.mm_per_px) and self.mm_per_px > 0):
            raise ValueError(f"CalibrationConfig.mm_per_px must be > 0, got {self.mm_per_px!r}")
        if len(self.origin_mm) != 2 or not all(math.isfinite(v) for v in self.origin_mm):
            raise ValueError(
                f"CalibrationConfig.origin_mm must be two finite numbers, got {self.origin_mm!r}"
            )
        for name in ("width_px", "height_px"):
            if not 1 <= getattr(self, name) <= 100_000:
                raise ValueError(
                    f"CalibrationConfig.{name} must be in [1, 100000], got {getattr(self, name)}"
                )

    def to_calibration(self) -> Calibration:
        """As the Platform's :class:`kvd.platform.Calibration`."""
        return Calibration(
            self.mm_per_px,
            (float(self.origin_mm[0]), float(self.origin_mm[1])),
            self.width_px,
            self.height_px,
        )


@dataclass(frozen=True)
class BenchConfig:
    """Everything :class:`kvd.hardware.platform.BenchPlatform` needs.

    Attributes:
        driver: ``"robot"`` (serial feeding robot) or ``"console"`` (master-slave console over TCP).
        robot: Serial link and motor parameters.
        console: Console address and timeouts.
        camera: Frame source.
        limits: S, R, d_f, d_b.
        calibration: mm per px and image frame.
        log_path: JSONL file of every command and reply (None: logging module only).
        targets_px: Target pixel (x, y) per branch (``LSA``, ``LCA``, ``BCA``) in frames of
            the calibration's size, picked once on the phantom (``kvd run --target``).
        start_tip_px: Where the tip lies in the frame at the start (out of the sheath);
            None: not checked. ``kvd run`` refuses to move when the tip it detects at the
            start is farther than ``start_tip_tolerance_px`` from it (wrong camera,
            calibration or detection).
        start_tip_tolerance_px: That tolerance, px of the calibrated frame.
        sheath_px: Where the wire comes out of the introducer sheath (or enters the view) in
            the calibrated frame, (x, y) px; None: unknown. The tip detector rejects
            candidates within ``kvd.perception.tip.SHEATH_RADIUS_MM`` of it, the wire's
            other visible end (recovering a lost tip would otherwise often pick it).
        seg_weights: FR-UNet weights for this bench (e.g. fine-tuned on its frames with
            ``kvd perception train-seg``); None: the shipped ones. ``--seg-weights`` wins.
        tip_weights: YOLOv8 tip weights for this bench; None: the shipped ones.
    """

    driver: str = "robot"
    robot: RobotConfig = field(default_factory=RobotConfig)
    console: ConsoleConfig = field(default_factory=ConsoleConfig)
    camera: BenchCameraConfig = field(default_factory=BenchCameraConfig)
    limits: ActionLimits = field(default_factory=ActionLimits)
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)
    log_path: str | None = None
    targets_px: dict[str, tuple[float, float]] = field(default_factory=dict)
    start_tip_px: tuple[float, float] | None = None
    start_tip_tolerance_px: float = 50.0
    sheath_px: tuple[float, float] | None = None
    seg_weights: str | None = None
    tip_weights: str | None = None

    def __post_init__(self) -> None:
        for name in ("seg_weights", "tip_weights"):
            value = getattr(self, name)
            if value is not None and not (isinstance(value, str) and value.strip()):
                raise ValueError(f"BenchConfig.{name} must be a file path or null, got {value!r}")
        if self.driver not in DRIVERS:
            raise ValueError(f"BenchConfig.driver must be one of {DRIVERS}, got {self.driver!r}")
        cal = self.calibration
        points = {f"targets_px.{k}": v for k, v in self.targets_px.items()}
        unknown = sorted(set(self.targets_px) - set(BRANCHES))
        if unknown:
            raise ValueError(f"BenchConfig.targets_px keys must be in {BRANCHES}, got {unknown}")
        if self.start_tip_px is not None:
            points["start_tip_px"] = self.start_tip_px
        if self.sheath_px is not None:
            points["sheath_px"] = self.sheath_px
        for name, xy in points.items():
            ok = len(xy) == 2 and all(isinstance(v, (int, float)) and math.isfinite(v) for v in xy)
            if not ok or not (0 <= xy[0] < cal.width_px and 0 <= xy[1] < cal.height_px):
                raise ValueError(
                    f"BenchConfig.{name} must be (x, y) px inside the {cal.width_px}x"
                    f"{cal.height_px} calibrated frame, got {xy!r}"
                )
        tol = self.start_tip_tolerance_px
        if not (isinstance(tol, (int, float)) and math.isfinite(tol) and tol > 0):
            raise ValueError(f"BenchConfig.start_tip_tolerance_px must be > 0, got {tol!r}")
        if self.driver == "console" and self.console.key_file is None:
            if not self.console.insecure_kvdc1:
                raise ValueError(
                    "BenchConfig.console.key_file is required with driver: console (KVDC2): "
                    "make the bench's key with `kvd bench keygen --out bench.key` and set "
                    "console.key_file: bench.key (or console.insecure_kvdc1: true for a console "
                    "that only speaks the unauthenticated KVDC1)"
                )

    def target_px(self, name: str) -> tuple[float, float]:
        """The target pixel of a branch.

        Raises:
            ValueError: The config has none for it (names the key to add).
        """
        if name not in self.targets_px:
            raise ValueError(
                f"the bench config has no target for {name!r}: add targets_px: {{{name}: [x, y]}} "
                f"(pixels of the {self.calibration.width_px}x{self.calibration.height_px} frame)"
            )
        x, y = self.targets_px[name]
        return float(x), float(y)


# Nested sections: (dotted key) -> dataclass.
_SECTIONS: dict[str, type] = {
    "": BenchConfig,
    "robot": RobotConfig,
    "robot.motor": MotorConfig,
    "console": ConsoleConfig,
    "camera": BenchCameraConfig,
    "limits": ActionLimits,
    "calibration": CalibrationConfig,
}


def _coerce(where: str, type_text: str, value: Any) -> Any:
    """``value`` checked against a field's annotation (``float``, ``int | None``,
    ``tuple[float, float]``, ``dict[str, tuple[float, float]]`` ...), as the dataclass expects
    it; ``ValueError`` naming the key otherwise. YAML writes 1000.0 as 1000 and tuples as
    lists, so ints become floats and lists tuples where the annotation says so."""
    options = [t.strip() for t in type_text.split(" | ")]
    if value is None:
        if "None" in options:
            return None
        raise ValueError(f"{where} must be set ({type_text}), got null")
    errors = []
    for option in (o for o in options if o != "None"):
        try:
            return _coerce_one(where, option, value)
        except ValueError as exc:
            errors.append(exc)
    if len(errors) == 1:
        raise errors[0]
    raise ValueError(f"{where} must be {type_text.replace(' | None', ' or null')}, got {value!r}")


def _number(where: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{where} must be a number, got {value!r}")
    try:
        return float(value)
    except OverflowError:
        raise ValueError(f"{where} is too large, got {value!r}") from None


def _coerce_one(where: str, option: str, value: Any) -> Any:
    if option.startswith("dict"):  # targets_px: {LSA: [x, y]}
        if not isinstance(value, dict):
            raise ValueError(f"{where} must be a mapping, got {value!r}")
        return {str(k): _coerce(f"{where}.{k}", "tuple[float, float]", v) for k, v in value.items()}
    if option.startswith("tuple"):
        n = option.count(",") + 1
        if not isinstance(value, (list, tuple)) or len(value) != n:
            raise ValueError(f"{where} must be a list of {n} numbers, got {value!r}")
        return tuple(_number(f"{where}[{k}]", v) for k, v in enumerate(value))
    if option == "float":
        return _number(where, value)
    if option == "int":
        number = _number(where, value)
        if not number.is_integer():
            raise ValueError(f"{where} must be an integer, got {value!r}")
        return int(value)
    if option == "bool":
        if not isinstance(value, bool):
            raise ValueError(f"{where} must be true or false, got {value!r}")
        return value
    if option == "str":
        if not isinstance(value, str):
            raise ValueError(f"{where} must be text, got {value!r}")
        return value
    return value


def _build(prefix: str, data: Any) -> Any:
    cls = _SECTIONS[prefix]
    name = prefix or "bench config"
    if not isinstance(data, dict):
        raise ValueError(f"{name} must be a mapping, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(str(k) for k in set(data) - set(fields))
    if unknown:
        raise ValueError(f"unknown key(s) {unknown} in {name}; allowed: {sorted(fields)}")
    kwargs = {}
    for key, value in data.items():
        dotted = f"{prefix}.{key}" if prefix else key
        if dotted in _SECTIONS:
            kwargs[key] = _build(dotted, value if value is not None else {})
        else:
            kwargs[key] = _coerce(dotted, str(fields[key].type), value)
    return cls(**kwargs)


def bench_config_from_dict(data: dict[str, Any]) -> BenchConfig:
    """Build and validate a :class:`BenchConfig`; unknown keys are errors that name the key."""
    return _build("", data or {})


def bench_config_to_dict(config: BenchConfig) -> dict[str, Any]:
    """Plain dict (lists for tuples) suitable for YAML."""

    def plain(value: Any) -> Any:
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
        if isinstance(value, tuple):
            return [plain(v) for v in value]
        if isinstance(value, dict):
            return {k: plain(v) for k, v in value.items()}
        return value

    return plain(config)


def load_bench_config(path: str | Path) -> BenchConfig:
    """Read and validate ``bench.yaml``.

    A relative ``console.key_file`` is taken relative to the config file's folder.

    Raises:
        FileNotFoundError: No such file.
        ValueError: Invalid content (the message names the key and the allowed range).
    """
    import yaml

    path = Path(path)
    with path.open(encoding="utf-8") as handle:
        try:
            data = yaml.safe_load(handle)
        except yaml.YAMLError as exc:
            raise ValueError(f"{path}: not valid YAML: {exc}") from exc
    try:
        config = bench_config_from_dict(data if data is not None else {})
    except (ValueError, TypeError) as exc:
        raise ValueError(f"{path}: {exc}") from exc
    key_file = config.console.key_file
    if key_file is not None and not Path(key_file).expanduser().is_absolute():
        # A key file next to its bench.yaml is found from wherever kvd runs.
        resolved = str((path.parent / Path(key_file).expanduser()).resolve())
        config = dataclasses.replace(
            config, console=dataclasses.replace(config.console, key_file=resolved)
        )
    return config


def save_bench_config(config: BenchConfig, path: str | Path) -> Path:
    """Write a config as YAML (comments of a hand-written file are not kept)."""
    import yaml

    from kvd.atomic import write_text

    text = yaml.safe_dump(bench_config_to_dict(config), sort_keys=False)
    return write_text(Path(path), text)  # `calibrate --write` never leaves half a config
