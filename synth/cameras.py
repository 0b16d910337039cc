"""Pinhole cameras and camera pairs with a controlled relative rotation.

Conventions (docs/architecture.md): OpenCV axes (x right, y down, z forward), poses are 4x4
float64 ``T_world_cam`` (camera-to-world), pixel centres at integer coordinates, world z is up,
and the object is centred at the origin with bounding radius 1 (scene units).

A pair is built by placing view 0 on a sphere around the object, looking at its centre, and
rigidly rotating it about the object centre by an angle ``theta`` drawn from the baseline range.
Because the rotation is rigid about the point both cameras look at, the relative rotation of the
pair is exactly ``theta`` and view 1 still looks at the centre.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from synth.config import Check, ConfigError, merge

#: Relative rotation ranges (degrees) of the GSO-Easy and GSO-Hard benchmark splits.
BASELINES: dict[str, tuple[float, float]] = {"easy": (15.0, 45.0), "hard": (60.0, 90.0)}


@dataclass
class Camera:
    """A pinhole camera.

    Attributes:
        K: 3x3 float64 intrinsics, OpenCV convention, pixel centres at integer coordinates.
        T_world_cam: 4x4 float64 camera-to-world pose, OpenCV axes.
        width: image width in pixels.
        height: image height in pixels.
    """

    K: np.ndarray
    T_world_cam: np.ndarray
    width: int
    height: int

    @property
    def center(self) -> np.ndarray:
        """(3,) camera centre in world coordinates (scene units)."""
        return self.T_world_cam[:3, 3].copy()

    @property
    def T_cam_world(self) -> np.ndarray:
        """4x4 world-to-camera transform."""
        return invert_pose(self.T_world_cam)


@dataclass
class CameraPair:
    """Two cameras looking at the object centre.

    Attributes:
        cam0, cam1: the two views.
        angle_deg: realised relative rotation angle between the views (the angle of R_1_0).
    """

    cam0: Camera
    cam1: Camera
    angle_deg: float

    @property
    def T_1_0(self) -> np.ndarray:
        """4x4 transform from camera-0 to camera-1 coordinates: ``X1 = R_1_0 @ X0 + t_1_0``."""
        return invert_pose(self.cam1.T_world_cam) @ self.cam0.T_world_cam


def invert_pose(T: np.ndarray) -> np.ndarray:
    """Inverse of a 4x4 rigid transform (exact transpose of the rotation, no general inverse)."""
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def parse_baseline(spec: str | Sequence[float]) -> tuple[float, float]:
    """Relative-rotation range (degrees) from "easy", "hard", "LO,HI" or [lo, hi].

    Raises:
        ValueError: if the spec is not one of those forms, or not ``0 <= lo <= hi <= 180``.
    """
    if isinstance(spec, str):
        key = spec.strip().lower()
        if key in BASELINES:
            return BASELINES[key]
        parts = [p.strip() for p in key.strip("[]()").split(",")]
        if len(parts) != 2:
            raise ValueError(
                f"baseline '{spec}' is neither a named range ({', '.join(BASELINES)}) nor 'LO,HI' "
                "in degrees (e.g. '30,50')"
            )
        try:
            values = [float(p) for p in parts]
        except ValueError:
            raise ValueError(f"baseline '{spec}': 'LO,HI' must be two numbers (degrees)") from None
    else:
        try:
            values = [float(v) for v in spec]
        except (TypeError, ValueError):
            raise ValueError(
                f"baseline {spec!r} must be 'easy', 'hard', 'LO,HI' or a pair of numbers (degrees)"
            ) from None
        if len(values) != 2:
            raise ValueError(f"baseline {spec!r} must hold exactly two angles [lo, hi] (degrees)")
    lo, hi = values
    if not (math.isfinite(lo) and math.isfinite(hi)) or not 0.0 <= lo <= hi <= 180.0:
        raise ValueError(
            f"baseline range [{lo}, {hi}] is invalid: need 0 <= lo <= hi <= 180 (degrees)"
        )
    return lo, hi


def intrinsics_from_fov(width: int, height: int, fov_deg: float) -> np.ndarray:
    """3x3 intrinsics with square pixels from the horizontal field of view (degrees).

    The image spans ``[-0.5, width - 0.5]`` in pixel coordinates, so the principal point at the
    image centre is ``((W - 1) / 2, (H - 1) / 2)`` and the full width ``W`` covers ``fov_deg``.
    """
    if not 0.0 < fov_deg < 180.0:
        raise ValueError(f"fov_deg must be in (0, 180), got {fov_deg}")
    f = 0.5 * width / math.tan(math.radians(fov_deg) / 2.0)
    return np.array(
        [[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]],
        dtype=np.float64,
    )


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle (degrees, in [0, 180]) of a 3x3 rotation matrix.

    Uses atan2 of the sine (from the skew part) and cosine (from the trace), which stays accurate
    near 0 and 180 degrees where arccos of the trace alone loses precision.
    """
    R = np.asarray(R, dtype=np.float64)
    cos = (np.trace(R) - 1.0) / 2.0
    skew = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    sin = np.linalg.norm(skew) / 2.0
    return math.degrees(math.atan2(sin, cos))


def axis_angle_matrix(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """3x3 rotation by ``angle_rad`` about ``axis`` (any non-zero length), Rodrigues' formula."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    A = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + math.sin(angle_rad) * A + (1.0 - math.cos(angle_rad)) * (A @ A)


def look_at_origin(center: np.ndarray, roll_rad: float = 0.0) -> np.ndarray:
    """4x4 OpenCV camera-to-world pose at ``center`` looking at the origin, world z up.

    With zero roll the image x axis is horizontal and image y points down in the world. At the
    poles (looking straight up or down) world y stands in for "up".
    """
    center = np.asarray(center, dtype=np.float64)
    z = -center / np.linalg.norm(center)
    up = np.array([0.0, 0.0, 1.0])
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=1)
    if roll_rad:
        c, s = math.cos(roll_rad), math.sin(roll_rad)
        R = R @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = center
    return T


def roll_deg(T_world_cam: np.ndarray) -> float:
    """Roll (degrees, in (-180, 180]) of a camera looking at the origin: the angle about its
    optical axis from the upright pose :func:`look_at_origin` gives at the same centre."""
    upright = look_at_origin(T_world_cam[:3, 3])[:3, :3]
    M = upright.T @ np.asarray(T_world_cam, dtype=np.float64)[:3, :3]
    return math.degrees(math.atan2(M[1, 0], M[0, 0]))


def orbit_deg(center0: np.ndarray, center1: np.ndarray) -> float:
    """Angle (degrees) between two camera centres seen from the object centre (the origin):
    how far the camera travelled around the object, whatever it did about its optical axis."""
    a, b = np.asarray(center0, np.float64), np.asarray(center1, np.float64)
    cos = float(a @ b) / (np.linalg.norm(a) * np.linalg.norm(b))
    return math.degrees(math.acos(np.clip(cos, -1.0, 1.0)))


def elevation_deg(center: np.ndarray) -> float:
    """Elevation (degrees) of a camera centre above the world xy plane, seen from the origin."""
    center = np.asarray(center, dtype=np.float64)
    return math.degrees(math.asin(np.clip(center[2] / np.linalg.norm(center), -1.0, 1.0)))


def distance_for_fill(focal_px: float, fill_px: float) -> float:
    """Distance at which the unit sphere's silhouette has diameter ``fill_px`` pixels.

    A sphere of radius 1 at distance D seen head-on projects to a circle of radius
    ``f / sqrt(D^2 - 1)``.
    """
    return math.sqrt(1.0 + (2.0 * focal_px / fill_px) ** 2)


def _as_range(value: Sequence[float] | float, name: str) -> tuple[float, float]:
    """``(lo, hi)`` from a pair ``[lo, hi]`` or from one number used for both ends.

    Raises:
        ValueError: naming ``name`` if ``value`` is neither, or if ``lo > hi``.
    """
    try:
        lo, hi = (float(value), float(value)) if np.isscalar(value) else map(float, value)
    except (TypeError, ValueError):  # no number, or not two of them
        raise ValueError(
            f"{name} {value!r} must be a range [lo, hi] of two numbers or one number for both"
        ) from None
    if not lo <= hi:  # also refuses NaN
        raise ValueError(f"{name} range [{lo}, {hi}] is invalid: need lo <= hi")
    return lo, hi


class CameraSampler:
    """Samples camera pairs around the object with a relative rotation in the baseline range."""

    default_conf = {
        "width": 640,
        "height": 480,
        "fov_deg": 50.0,
        "baseline": [15.0, 45.0],  # relative rotation angle range, degrees (or "easy"/"hard")
        "elevation_deg": [-10.0, 60.0],  # elevation range of both views (world z is up)
        "fill_fraction": [0.45, 0.75],  # unit-sphere diameter / shorter image side
        "roll_deg": 20.0,  # max random roll of view 0 (of both views with view1: upright)
        "scale_jitter": 0.1,  # view 1 distance multiplied by a factor in [1-j, 1+j]
        "max_tries": 100,
        # "rotated": view 0 turned about a random axis through the object, so view 1's roll
        # is free (when the axis is near the optical axis the camera mostly spins in place);
        # "upright": view 1 is an upright look-at view too (roll within roll_deg), moved
        # around the object until the relative rotation is the drawn angle
        "view1": "rotated",
    }
    #: Value checks (:func:`synth.config.check_values`); ``baseline`` is checked by
    #: :func:`parse_baseline`, which also reads its named presets.
    conf_checks = {
        "width": Check("int", low=8, high=8192),
        "height": Check("int", low=8, high=8192),
        "fov_deg": Check("float", above=0, below=180),
        # One number for both ends is allowed: the sampler reads them with _as_range.
        "elevation_deg": Check("range", low=-90, high=90, scalar=True),
        "fill_fraction": Check("range", above=0, scalar=True),
        "roll_deg": Check("float", low=0, high=180),
        "scale_jitter": Check("float", low=0, below=1),
        "max_tries": Check("int", low=1),
        "view1": Check("str", choices=("rotated", "upright")),
    }

    def __init__(self, conf: dict | None = None):
        self.conf = merge(self.default_conf, conf)
        c = self.conf
        self.baseline = parse_baseline(c["baseline"])
        self.elevation = _as_range(c["elevation_deg"], "elevation_deg")
        if not -90.0 <= self.elevation[0] <= self.elevation[1] <= 90.0:
            raise ValueError(f"elevation_deg {self.elevation} must lie within [-90, 90]")
        self.fill = _as_range(c["fill_fraction"], "fill_fraction")
        if not 0.0 < self.fill[0] <= self.fill[1]:
            raise ValueError(f"fill_fraction {self.fill} must be positive")
        if not 0.0 <= c["scale_jitter"] < 1.0:
            raise ValueError(f"scale_jitter must be in [0, 1), got {c['scale_jitter']}")
        if int(c["max_tries"]) < 1:
            raise ValueError("max_tries must be at least 1")
        self.K = intrinsics_from_fov(int(c["width"]), int(c["height"]), float(c["fov_deg"]))

    def _camera(self, T_world_cam: np.ndarray) -> Camera:
        c = self.conf
        return Camera(self.K.copy(), T_world_cam, int(c["width"]), int(c["height"]))

    def _sample_view0(self, rng: np.random.Generator) -> np.ndarray:
        c = self.conf
        azimuth = rng.uniform(0.0, 2.0 * math.pi)
        elevation = math.radians(rng.uniform(*self.elevation))
        fill_px = rng.uniform(*self.fill) * min(int(c["width"]), int(c["height"]))
        dist = distance_for_fill(self.K[0, 0], fill_px)
        direction = np.array(
            [
                math.cos(elevation) * math.cos(azimuth),
                math.cos(elevation) * math.sin(azimuth),
                math.sin(elevation),
            ]
        )
        roll = math.radians(rng.uniform(-1.0, 1.0) * float(c["roll_deg"]))
        return look_at_origin(dist * direction, roll)

    def sample(self, rng: np.random.Generator) -> CameraPair:
        """Draw a pair; ``theta`` is drawn once so its distribution stays uniform in the range.

        Raises:
            ConfigError: if no view 1 within the elevation range was found in ``max_tries``
                draws of view 0 and rotation axis (an infeasible configuration).
        """
        c = self.conf
        theta = math.radians(rng.uniform(*self.baseline))
        lo, hi = self.elevation
        for _ in range(int(c["max_tries"])):
            T0 = self._sample_view0(rng)
            if c["view1"] == "upright":
                T1 = self._upright_view1(rng, T0, math.degrees(theta))
                if T1 is None:
                    continue
            else:
                axis = rng.normal(size=3)
                while np.linalg.norm(axis) < 1e-12:  # measure zero; keep the axis well defined
                    axis = rng.normal(size=3)
                rot = np.eye(4)
                rot[:3, :3] = axis_angle_matrix(axis, theta)
                T1 = rot @ T0  # rigid rotation about the object centre (the world origin)
            if not lo - 1e-9 <= elevation_deg(T1[:3, 3]) <= hi + 1e-9:
                continue
            j = float(c["scale_jitter"])
            # Scaling the centre along the viewing ray keeps the orientation (and thus theta).
            T1[:3, 3] *= rng.uniform(1.0 - j, 1.0 + j)
            cam0, cam1 = self._camera(T0), self._camera(T1)
            angle = rotation_angle_deg((invert_pose(T1) @ T0)[:3, :3])
            return CameraPair(cam0, cam1, angle)
        raise ConfigError(  # the settings leave (almost) no room for view 1: the user's to fix
            f"CameraSampler: no view 1 with elevation in [{lo}, {hi}] deg after "
            f"{c['max_tries']} tries at a relative rotation of {math.degrees(theta):.1f} deg; "
            "widen elevation_deg or raise max_tries"
        )

    #: orbit angles (radians) searched for the drawn relative rotation, 2 deg apart
    _ORBIT_GRID = np.linspace(0.0, math.pi, 91)

    def _upright_view1(
        self, rng: np.random.Generator, T0: np.ndarray, theta_deg: float
    ) -> np.ndarray | None:
        """View 1 with ``view1: upright``: a look-at view with its own roll within
        ``roll_deg``, moved from view 0's centre around the object (about an axis through the
        origin, perpendicular to view 0's centre, in a random direction) by the smallest orbit
        angle that makes the relative rotation ``theta_deg``. None when this draw of roll and
        direction cannot reach it (the rolls alone differ by more; the caller draws again)."""
        c0 = T0[:3, 3]
        n = c0 / np.linalg.norm(c0)
        travel = rng.normal(size=3)
        travel -= (travel @ n) * n
        roll1 = math.radians(rng.uniform(-1.0, 1.0) * float(self.conf["roll_deg"]))
        if np.linalg.norm(travel) < 1e-9:
            return None
        axis = np.cross(n, travel)
        R0 = T0[:3, :3]

        def view(alpha: float) -> np.ndarray:
            return look_at_origin(axis_angle_matrix(axis, alpha) @ c0, roll1)

        def excess(alpha: float) -> float:  # relative rotation minus the drawn angle, degrees
            return rotation_angle_deg(view(alpha)[:3, :3].T @ R0) - theta_deg

        values = [excess(a) for a in self._ORBIT_GRID]
        if values[0] >= 0.0:
            return None
        above = next((i for i, v in enumerate(values) if v >= 0.0), None)
        if above is None:
            return None
        a, b = float(self._ORBIT_GRID[above - 1]), float(self._ORBIT_GRID[above])
        for _ in range(50):  # bisection to float precision (2 deg / 2**50)
            mid = 0.5 * (a + b)
            a, b = (mid, b) if excess(mid) < 0.0 else (a, mid)
        if abs(excess(b)) > 1e-6:  # a jump (the path crossed a pole), not a root
            return None
        return view(b)
