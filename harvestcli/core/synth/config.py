"""Settings of a synthetic run, and the parsers for the `--size` and `--distance` option strings."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from harvestcli.core.errors import UsageError
from harvestcli.core.records import CameraIntrinsics

FORMATS = ("folder", "ros1", "ros2", "mcap")
OCCLUSION_LEVELS = ("low", "medium", "high")
LOOKS = ("default", "bright")  # "bright": an experiment towards the real tiles' look (see scene.brighten)

# Intel RealSense D435 colour stream at 640x480: fx = fy ~ 615 px. Scaled with the width (square pixels).
D435_FX_640 = 615.0
MAX_RANGE_M = 3.0
MIN_RANGE_M = 0.15
STAMP0_NS = 1_700_000_000_000_000_000
FRAME_PERIOD_NS = 100_000_000  # 10 Hz: frames are independent scenes, the spacing only orders them
CAMERA_FRAME_ID = "camera_color_optical_frame"


def parse_size(text: str) -> tuple[int, int]:
    """'640x480' → (640, 480)."""
    parts = str(text).lower().replace("*", "x").split("x")
    try:
        w, h = (int(p) for p in parts)
    except ValueError:
        raise UsageError(f"--size must look like 640x480, got {text!r}") from None
    if not (16 <= w <= 4096 and 16 <= h <= 4096):
        raise UsageError(f"--size {w}x{h} is outside 16..4096 pixels per side")
    return w, h


def parse_range(text: str) -> tuple[float, float]:
    """'0.3-1.5' → (0.3, 1.5); a single number means a fixed distance."""
    s = str(text).strip()
    try:
        if "-" in s[1:]:
            i = s.index("-", 1)
            lo, hi = float(s[:i]), float(s[i + 1:])
        else:
            lo = hi = float(s)
    except ValueError:
        raise UsageError(f"--distance must look like 0.3-1.5 (metres), got {text!r}") from None
    if not (0.2 <= lo <= hi <= 2.5):
        raise UsageError(f"--distance {lo}-{hi}: the canopy must lie 0.2..2.5 m from the camera, low <= high")
    return lo, hi


@dataclass(frozen=True, kw_only=True)
class SynthConfig:
    """What `harvest synth` makes. Everything a frame looks like follows from (seed, frame index, these settings)."""

    frames: int = 4
    seed: int = 0
    format: str = "folder"
    width: int = 640
    height: int = 480
    distance_m: tuple[float, float] = (0.3, 1.5)
    occlusion: str = "medium"
    look: str = "default"

    def __post_init__(self) -> None:
        if self.frames < 1:
            raise UsageError(f"--frames must be at least 1, got {self.frames}")
        if self.seed < 0:
            raise UsageError(f"--seed must not be negative, got {self.seed}")
        if self.format not in FORMATS:
            raise UsageError(f"--format must be one of {', '.join(FORMATS)}, got {self.format!r}")
        if self.occlusion not in OCCLUSION_LEVELS:
            raise UsageError(f"--occlusion must be one of {', '.join(OCCLUSION_LEVELS)}, got {self.occlusion!r}")
        if self.look not in LOOKS:
            raise UsageError(f"look must be one of {', '.join(LOOKS)}, got {self.look!r}")

    @property
    def intrinsics(self) -> CameraIntrinsics:
        f = D435_FX_640 * self.width / 640.0
        return CameraIntrinsics(fx=f, fy=f, cx=(self.width - 1) / 2.0, cy=(self.height - 1) / 2.0,
                                width=self.width, height=self.height, distortion=(0.0, 0.0, 0.0, 0.0, 0.0))

    def stamp_ns(self, index: int) -> int:
        return STAMP0_NS + index * FRAME_PERIOD_NS

    def to_args(self) -> dict[str, Any]:
        """The settings as written to args.yaml (and compared on --resume)."""
        args: dict[str, Any] = {
            "frames": self.frames, "seed": self.seed, "format": self.format, "size": f"{self.width}x{self.height}",
            "distance": f"{self.distance_m[0]}-{self.distance_m[1]}", "occlusion": self.occlusion,
        }
        if self.look != "default":  # the default's args.yaml (and so its bytes) stay as they were
            args["look"] = self.look
        return args
