"""Pinhole camera with OpenCV's 5-term distortion, posed in court millimetres.

World frame (docs/architecture.md): origin on the line's outer edge, x along the line, y across it
(positive = OUT), z up. Camera frame is OpenCV's: x right, y down, z forward.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from appliance.errors import UsageError


def _f64(a: Any, shape: tuple[int, ...]) -> np.ndarray:
    return np.asarray(a, dtype=np.float64).reshape(shape)


@dataclass
class PinholeCamera:
    K: np.ndarray
    dist: np.ndarray
    rvec: np.ndarray
    tvec: np.ndarray
    width: int
    height: int
    _R: np.ndarray = field(init=False, repr=False, compare=False)
    _r2_valid: float = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        self.K = _f64(self.K, (3, 3))
        d = np.zeros(5)
        given = np.asarray(self.dist if self.dist is not None else [], dtype=np.float64).ravel()
        if given.size > 5:
            raise UsageError("only the 5-term OpenCV distortion model is supported", hint="pass k1 k2 p1 p2 k3")
        d[: given.size] = given
        self.dist = d
        self.rvec = _f64(self.rvec, (3,))
        self.tvec = _f64(self.tvec, (3,))
        self.width, self.height = int(self.width), int(self.height)
        self._R = cv2.Rodrigues(self.rvec)[0]
        self._r2_valid = self._valid_field_r2()

    def _valid_field_r2(self) -> float:
        """Largest normalized r² the lens model maps faithfully.

        The radial polynomial r(1 + k1 r² + k2 r⁴ + k3 r⁶) turns back beyond some radius, which would
        fold points far outside the view back into the image; real lenses never do. Take the first
        radius where it stops growing, and no further than 1.5× the image corner's radius.
        """
        k1, k2, _, _, k3 = self.dist
        corners = np.array([[0, 0], [self.width, 0], [0, self.height], [self.width, self.height]], float)
        Kinv = np.linalg.inv(self.K)
        hom = np.concatenate([corners, np.ones((4, 1))], axis=1) @ Kinv.T
        r_corner = float(np.sqrt(((hom[:, :2] / hom[:, 2:3]) ** 2).sum(axis=1)).max())
        r = np.linspace(1e-3, 3.0 * r_corner, 3000)
        r2 = r * r
        slope = 1.0 + 3 * k1 * r2 + 5 * k2 * r2**2 + 7 * k3 * r2**3  # d/dr of the distorted radius
        bad = np.nonzero(slope <= 0.05)[0]
        r_max = min(float(r[bad[0]]) if bad.size else np.inf, 1.5 * r_corner)
        return r_max * r_max

    def in_field(self, points_mm: np.ndarray) -> np.ndarray:
        """(N,) bool: in front of the camera and inside the region the lens model is valid for."""
        pc = self.to_camera(points_mm)
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            r2 = (pc[:, 0] ** 2 + pc[:, 1] ** 2) / (z * z)
        return (z > 0) & (r2 <= self._r2_valid)

    # ------------------------------------------------------------------ pose
    @property
    def R(self) -> np.ndarray:
        """World → camera rotation."""
        return self._R

    @property
    def center_mm(self) -> np.ndarray:
        """Camera centre in court mm."""
        return -self._R.T @ self.tvec

    @property
    def focal_px(self) -> float:
        return float(self.K[0, 0])

    def to_camera(self, points_mm: np.ndarray) -> np.ndarray:
        """(N,3) world mm → (N,3) camera-frame mm."""
        p = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
        return p @ self._R.T + self.tvec

    # ------------------------------------------------------------------ projection
    def distort_normalized(self, xn: np.ndarray, yn: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Apply the distortion to normalized coordinates and map them to pixels."""
        k1, k2, p1, p2, k3 = self.dist
        r2 = xn * xn + yn * yn
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = xn * radial + 2.0 * p1 * xn * yn + p2 * (r2 + 2.0 * xn * xn)
        yd = yn * radial + p1 * (r2 + 2.0 * yn * yn) + 2.0 * p2 * xn * yn
        K = self.K
        return K[0, 0] * xd + K[0, 1] * yd + K[0, 2], K[1, 1] * yd + K[1, 2]

    def project(self, points_mm: np.ndarray) -> np.ndarray:
        """(N,3) court mm → (N,2) pixels; the same numbers as cv2.projectPoints (vectorised numpy)."""
        pc = self.to_camera(points_mm)
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xn, yn = pc[:, 0] / z, pc[:, 1] / z
        u, v = self.distort_normalized(xn, yn)
        return np.stack([u, v], axis=1)

    def project_cv2(self, points_mm: np.ndarray) -> np.ndarray:
        p = np.asarray(points_mm, dtype=np.float64).reshape(-1, 1, 3)
        return cv2.projectPoints(p, self.rvec, self.tvec, self.K, self.dist)[0].reshape(-1, 2)

    def undistort_px(self, pixels: np.ndarray) -> np.ndarray:
        """(N,2) pixels → (N,2) undistorted normalized coordinates (iterated to 1e-12)."""
        src = np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
        if not np.any(self.dist):
            Kinv = np.linalg.inv(self.K)
            h = np.concatenate([src.reshape(-1, 2), np.ones((src.shape[0], 1))], axis=1) @ Kinv.T
            return h[:, :2] / h[:, 2:3]
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-12)
        eye = np.eye(3)
        return cv2.undistortPoints(src, self.K, self.dist, R=eye, P=eye, criteria=crit).reshape(-1, 2)

    def rays_world(self, pixels: np.ndarray) -> np.ndarray:
        """(N,2) pixels → (N,3) world-frame ray directions (not normalised; camera z = 1)."""
        n = self.undistort_px(pixels)
        d = np.concatenate([n, np.ones((n.shape[0], 1))], axis=1)
        return d @ self._R  # R.T applied to row vectors

    def ground_point(self, pixels: np.ndarray, z_mm: float = 0.0) -> np.ndarray:
        """(N,2) pixels → (N,2) court xy where each ray meets the plane z = z_mm (NaN if it does not)."""
        d = self.rays_world(pixels)
        c = self.center_mm
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (z_mm - c[2]) / d[:, 2]
        s = np.where(s > 0, s, np.nan)
        return c[:2] + s[:, None] * d[:, :2]

    def sphere_radius_px(self, center_mm: np.ndarray, radius_mm: float) -> np.ndarray:
        """Apparent radius (px, focal-length scale) of a sphere: f·tan(asin(r/|C|))."""
        pc = self.to_camera(center_mm)
        dist = np.linalg.norm(pc, axis=1)
        return self.focal_px * radius_mm / np.sqrt(np.maximum(dist * dist - radius_mm**2, 1e-9))

    def silhouette_center_px(self, center_mm: np.ndarray, radius_mm: float) -> np.ndarray:
        """Centre of the ellipse that is the sphere's outline on the undistorted image, mapped to pixels.

        Off-axis it lies farther from the principal point than the projected 3D centre."""
        pc = self.to_camera(center_mm)
        out = np.empty((pc.shape[0], 2))
        for i, c in enumerate(pc):
            # Outline cone: (d·c)² = |d|²(|c|² - r²). As a conic in (x, y, 1): M = c cᵀ - (|c|² - r²) I.
            M = np.outer(c, c) - (c @ c - radius_mm**2) * np.eye(3)
            A = M[:2, :2]
            b = M[:2, 2]
            xc = -np.linalg.solve(A, b)
            u, v = self.distort_normalized(np.array([xc[0]]), np.array([xc[1]]))
            out[i] = (u[0], v[0])
        return out

    # ------------------------------------------------------------------ construction / io
    @classmethod
    def look_at(
        cls,
        eye_mm: Any,
        target_mm: Any,
        focal_px: float,
        width: int,
        height: int,
        dist: Any = None,
        up: Any = (0.0, 0.0, 1.0),
        roll_deg: float = 0.0,
    ) -> "PinholeCamera":
        eye = _f64(eye_mm, (3,))
        fwd = _f64(target_mm, (3,)) - eye
        fwd /= np.linalg.norm(fwd)
        right = np.cross(fwd, _f64(up, (3,)))
        if np.linalg.norm(right) < 1e-9:
            raise UsageError("look_at: the view direction is parallel to up", hint="tilt the camera a little")
        right /= np.linalg.norm(right)
        down = np.cross(fwd, right)
        if roll_deg:  # turn the image clockwise about the optical axis
            a = np.radians(roll_deg)
            right, down = np.cos(a) * right + np.sin(a) * down, -np.sin(a) * right + np.cos(a) * down
        R = np.stack([right, down, fwd])  # rows: camera axes in world coordinates
        rvec = cv2.Rodrigues(R)[0].ravel()
        tvec = -R @ eye
        K = np.array([[focal_px, 0.0, (width - 1) / 2.0], [0.0, focal_px, (height - 1) / 2.0], [0.0, 0.0, 1.0]])
        return cls(K=K, dist=np.zeros(5) if dist is None else dist, rvec=rvec, tvec=tvec, width=width, height=height)

    def tilted(self, deg: float) -> "PinholeCamera":
        """The same camera, its mount knocked: turned `deg` degrees about its own x axis (the view
        tips down for positive degrees), from the same place."""
        dR = cv2.Rodrigues(np.array([-np.deg2rad(deg), 0.0, 0.0]))[0]
        R = dR @ self._R
        return PinholeCamera(K=self.K, dist=self.dist, rvec=cv2.Rodrigues(R)[0].ravel(), tvec=-R @ self.center_mm,
                             width=self.width, height=self.height)

    def to_dict(self) -> dict[str, Any]:
        return {
            "K": self.K.tolist(),
            "dist": self.dist.tolist(),
            "rvec": self.rvec.tolist(),
            "tvec": self.tvec.tolist(),
            "width": self.width,
            "height": self.height,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "PinholeCamera":
        return cls(K=d["K"], dist=d["dist"], rvec=d["rvec"], tvec=d["tvec"], width=d["width"], height=d["height"])
