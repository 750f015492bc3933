"""Camera calibration against the court: intrinsics from a board, pose from court marks.

The court frame is in mm (origin on the line's outer edge, x along, y across towards OUT, z up).
`calibrate_from_marks` solves the pose with solvePnP and refines it (optionally with the focal
length and radial distortion) by least squares on the marks, keeping the parameter covariance so
the bounce fit can add the calibration's own uncertainty to every call.
"""

from __future__ import annotations

import json
import logging
import math
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import cv2
import numpy as np
from scipy.optimize import least_squares

from appliance.errors import CourtsideError
from appliance.log import log_event

log = logging.getLogger("courtside.calibration")

CALIBRATION_VERSION = 1
DEFAULT_MAX_RMS_PX = 2.0
# Intrinsic parameters that may be refined on the court marks, in the order of the vector.
REFINABLE = ("f", "c", "k1", "k2")


class CalibrationError(CourtsideError):
    """The calibration input is degenerate or the file is unusable."""


# --------------------------------------------------------------------------- records
@dataclass
class Marks:
    """Court marks clicked in one camera image (marks.json)."""

    image_size: tuple[int, int]  # (w, h)
    court_mm: np.ndarray  # (N, 2) on z = 0
    image_px: np.ndarray  # (N, 2)
    K: np.ndarray | None = None
    dist: np.ndarray | None = None


@dataclass
class Calibration:
    """A calibrated camera: court mm (z up) → image px."""

    K: np.ndarray
    dist: np.ndarray
    rvec: np.ndarray
    tvec: np.ndarray
    image_size: tuple[int, int]
    rms_px: float
    rms_mm: float
    created: str = ""
    refined: tuple[str, ...] = ()
    # Covariance of the parameter vector (pose 6 + refined intrinsics), px² scale included.
    param_cov: np.ndarray | None = None
    marks_court_mm: np.ndarray | None = None
    marks_image_px: np.ndarray | None = None
    version: int = CALIBRATION_VERSION
    _Hinv: np.ndarray | None = field(default=None, repr=False, compare=False)

    # ---------------------------------------------------------------- geometry
    @property
    def R(self) -> np.ndarray:
        return cv2.Rodrigues(np.asarray(self.rvec, float).reshape(3, 1))[0]

    @property
    def camera_center_mm(self) -> np.ndarray:
        return (-self.R.T @ np.asarray(self.tvec, float).reshape(3)).astype(float)

    @property
    def H(self) -> np.ndarray:
        """Homography court (x, y, 1) mm on z = 0 → undistorted image px."""
        R = self.R
        Hm = self.K @ np.column_stack([R[:, 0], R[:, 1], np.asarray(self.tvec, float).reshape(3)])
        return Hm / Hm[2, 2]

    def project(self, points_mm: np.ndarray) -> np.ndarray:
        """(N, 3) court mm → (N, 2) distorted image px."""
        pts = np.asarray(points_mm, float).reshape(-1, 3)
        uv, _ = cv2.projectPoints(pts, np.asarray(self.rvec, float), np.asarray(self.tvec, float), self.K, self.dist)
        return uv.reshape(-1, 2)

    def undistort_px(self, uv: np.ndarray) -> np.ndarray:
        """Distorted px → ideal pinhole px (same K)."""
        pts = np.asarray(uv, float).reshape(-1, 1, 2)
        if not np.any(self.dist):
            return pts.reshape(-1, 2).copy()
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-6)
        und = cv2.undistortPoints(pts, self.K, self.dist, R=np.eye(3), P=self.K, criteria=crit)
        return und.reshape(-1, 2)

    def image_to_court(self, uv: np.ndarray, z_mm: float = 0.0) -> np.ndarray:
        """Image px → the court point (x, y) where the pixel's ray meets the plane z = z_mm."""
        und = self.undistort_px(uv)
        C = self.camera_center_mm
        rays = (self.R.T @ (np.linalg.inv(self.K) @ np.column_stack([und, np.ones(len(und))]).T)).T
        s = (z_mm - C[2]) / rays[:, 2]
        return (C[None, :] + s[:, None] * rays)[:, :2]

    def mm_per_px(self, x_mm: float, y_mm: float) -> float:
        """Size of one image pixel on the court at (x, y): the larger axis of the local footprint."""
        p = np.array([[x_mm, y_mm, 0.0], [x_mm + 10.0, y_mm, 0.0], [x_mm, y_mm + 10.0, 0.0]])
        uv = self.project(p)
        J = np.column_stack([(uv[1] - uv[0]) / 10.0, (uv[2] - uv[0]) / 10.0])  # px per mm
        s = np.linalg.svd(J, compute_uv=False)
        return float(1.0 / max(s[-1], 1e-9))

    def covers(self, x_mm: float, y_mm: float, margin_mm: float = 1000.0) -> bool:
        """Whether (x, y) lies within the marks' region (convex hull grown by margin_mm)."""
        if self.marks_court_mm is None or len(self.marks_court_mm) < 3:
            return True
        hull = cv2.convexHull(np.asarray(self.marks_court_mm, np.float32))
        d = cv2.pointPolygonTest(hull, (float(x_mm), float(y_mm)), True)
        return bool(d >= -margin_mm)

    # ---------------------------------------------------------------- parameters
    def params(self) -> np.ndarray:
        return _pack(self.rvec, self.tvec, self.K, self.dist, self.refined)

    def with_params(self, p: np.ndarray) -> "Calibration":
        """A copy with the parameter vector replaced (for uncertainty propagation)."""
        rvec, tvec, K, dist = _unpack(np.asarray(p, float), self.K, self.dist, self.refined)
        return Calibration(
            K=K, dist=dist, rvec=rvec, tvec=tvec, image_size=self.image_size, rms_px=self.rms_px,
            rms_mm=self.rms_mm, created=self.created, refined=self.refined, param_cov=self.param_cov,
            marks_court_mm=self.marks_court_mm, marks_image_px=self.marks_image_px,
        )

    def check_image_size(self, width: int, height: int) -> None:
        if (int(width), int(height)) != tuple(self.image_size):
            raise CalibrationError(
                f"calibration is for {self.image_size[0]}x{self.image_size[1]} images, the clip is {width}x{height}",
                hint="calibrate this camera at the resolution it records (courtside calibrate --marks …)",
            )

    # ---------------------------------------------------------------- file
    def to_json(self) -> dict[str, Any]:
        return {
            "version": self.version,
            "created": self.created,
            "image_size": [int(self.image_size[0]), int(self.image_size[1])],
            "K": np.asarray(self.K, float).tolist(),
            "dist": np.asarray(self.dist, float).ravel().tolist(),
            "rvec": np.asarray(self.rvec, float).ravel().tolist(),
            "tvec": np.asarray(self.tvec, float).ravel().tolist(),
            "R": self.R.tolist(),
            "H_court_to_image": self.H.tolist(),
            "rms_px": self.rms_px,
            "rms_mm": self.rms_mm,
            "refined": list(self.refined),
            "param_cov": None if self.param_cov is None else np.asarray(self.param_cov).tolist(),
            "marks": None
            if self.marks_court_mm is None
            else [
                {"court_mm": c.tolist(), "image_px": i.tolist()}
                for c, i in zip(np.asarray(self.marks_court_mm), np.asarray(self.marks_image_px))
            ],
        }

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_json(), indent=1) + "\n")


def calibration_from_json(data: dict[str, Any]) -> Calibration:
    try:
        version = int(data["version"])
        if version > CALIBRATION_VERSION:
            raise CalibrationError(
                f"calibration file version {version} is newer than this courtside ({CALIBRATION_VERSION})",
                hint="update courtside or recalibrate",
            )
        marks = data.get("marks") or None
        cov = data.get("param_cov")
        return Calibration(
            K=np.array(data["K"], float).reshape(3, 3),
            dist=np.array(data["dist"], float).ravel(),
            rvec=np.array(data["rvec"], float).reshape(3),
            tvec=np.array(data["tvec"], float).reshape(3),
            image_size=(int(data["image_size"][0]), int(data["image_size"][1])),
            rms_px=float(data["rms_px"]),
            rms_mm=float(data.get("rms_mm", float("nan"))),
            created=str(data.get("created", "")),
            refined=tuple(data.get("refined", ())),
            param_cov=None if cov is None else np.array(cov, float),
            marks_court_mm=None if not marks else np.array([m["court_mm"] for m in marks], float),
            marks_image_px=None if not marks else np.array([m["image_px"] for m in marks], float),
            version=version,
        )
    except CalibrationError:
        raise
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise CalibrationError(
            f"calibration file is not usable: {exc!r}", hint="write a new one with courtside calibrate --marks"
        ) from exc


def _read_json(path: str | Path, what: str, missing_hint: str, bad_hint: str) -> Any:
    """The parsed JSON of a user-given file; a missing or unreadable one is a CalibrationError."""
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError as exc:
        raise CalibrationError(f"no {what} file at {path}", hint=missing_hint) from exc
    except (OSError, json.JSONDecodeError) as exc:
        raise CalibrationError(f"cannot read {what} {path}: {exc}", hint=bad_hint) from exc


def load_calibration(path: str | Path) -> Calibration:
    data = _read_json(path, "calibration", "run courtside calibrate --marks marks.json --out calib.json",
                      "recreate it with courtside calibrate")
    if not isinstance(data, dict):
        raise CalibrationError(f"calibration {path} is not a JSON object", hint="recreate it with courtside calibrate")
    return calibration_from_json(data)


def calibration_state(path: str, width: int, height: int) -> dict[str, Any]:
    """Whether a camera's calibration file can measure its frames (the daemon checks every
    camera's at start, on reload and after each call): {"state": "none"} without a file;
    {"state": "ok", "path", "rms_px", "rms_mm", "created"}; or {"state": "unusable", "path",
    "error", "hint"} for a file that is missing, corrupt or for another image size."""
    if not path:
        return {"state": "none"}
    try:
        cal = load_calibration(path)
        cal.check_image_size(width, height)
    except CalibrationError as exc:
        return {"state": "unusable", "path": str(path), "error": exc.message, "hint": exc.hint}
    return {"state": "ok", "path": str(path), "rms_px": round(float(cal.rms_px), 2),
            "rms_mm": None if cal.rms_mm is None else round(float(cal.rms_mm), 1), "created": cal.created}


def load_marks(path: str | Path) -> Marks:
    data = _read_json(path, "marks", "give the marks JSON clicked on the camera image", "check the JSON syntax")
    return marks_from_json(data)


def marks_from_json(data: Any) -> Marks:
    try:
        w, h = (int(v) for v in data["image_size"])
        court = np.array([m["court_mm"][:2] for m in data["marks"]], float).reshape(-1, 2)
        img = np.array([m["image_px"][:2] for m in data["marks"]], float).reshape(-1, 2)
        intr = data.get("intrinsics") or {}
        K = np.array(intr["K"], float).reshape(3, 3) if intr.get("K") is not None else None
        dist = np.array(intr.get("dist") or [0.0] * 5, float).ravel() if K is not None else None
    except (KeyError, TypeError, ValueError) as exc:
        raise CalibrationError(
            f"marks file is malformed: {exc!r}",
            hint='expected {"image_size": [w, h], "marks": [{"court_mm": [x, y], "image_px": [u, v]}, …]}',
        ) from exc
    return Marks(image_size=(w, h), court_mm=court, image_px=img, K=K, dist=dist)


# --------------------------------------------------------------------------- parameter vector
def _dist5(dist: np.ndarray | None) -> np.ndarray:
    d = np.zeros(5) if dist is None else np.asarray(dist, float).ravel()
    if len(d) < 5:
        d = np.concatenate([d, np.zeros(5 - len(d))])
    return d


def _pack(rvec: np.ndarray, tvec: np.ndarray, K: np.ndarray, dist: np.ndarray, refined: Sequence[str]) -> np.ndarray:
    p = [*np.asarray(rvec, float).ravel(), *np.asarray(tvec, float).ravel()]
    d = _dist5(dist)
    for name in refined:
        if name == "f":
            p.append(K[0, 0])
        elif name == "c":
            p += [K[0, 2], K[1, 2]]
        elif name == "k1":
            p.append(d[0])
        elif name == "k2":
            p.append(d[1])
    return np.array(p, float)


def _unpack(p: np.ndarray, K0: np.ndarray, dist0: np.ndarray, refined: Sequence[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    K = np.array(K0, float).copy()
    d = _dist5(dist0).copy()
    aspect = K0[1, 1] / K0[0, 0]
    i = 6
    for name in refined:
        if name == "f":
            K[0, 0], K[1, 1] = p[i], p[i] * aspect
            i += 1
        elif name == "c":
            K[0, 2], K[1, 2] = p[i], p[i + 1]
            i += 2
        elif name == "k1":
            d[0] = p[i]
            i += 1
        elif name == "k2":
            d[1] = p[i]
            i += 1
    return p[:3].copy(), p[3:6].copy(), K, d


def _jac_columns(jac: np.ndarray, K0: np.ndarray, refined: Sequence[str]) -> np.ndarray:
    """Select/combine projectPoints' Jacobian columns (r, t, fx, fy, cx, cy, k1, k2, …) for our vector."""
    cols = [jac[:, :6]]
    aspect = K0[1, 1] / K0[0, 0]
    for name in refined:
        if name == "f":
            cols.append((jac[:, 6] + aspect * jac[:, 7])[:, None])
        elif name == "c":
            cols.append(jac[:, 8:10])
        elif name == "k1":
            cols.append(jac[:, 10:11])
        elif name == "k2":
            cols.append(jac[:, 11:12])
    return np.hstack(cols)


# --------------------------------------------------------------------------- checks
def _check_marks(marks: Marks, expected_image_size: tuple[int, int] | None) -> None:
    n = len(marks.court_mm)
    if n < 4:
        raise CalibrationError(f"only {n} court marks; at least 4 are needed", hint="click at least 4 (better 20+) court marks spread over the view")
    if len(marks.image_px) != n:
        raise CalibrationError("marks have different numbers of court and image points", hint="give both court_mm and image_px for every mark")
    w, h = marks.image_size
    if w <= 0 or h <= 0:
        raise CalibrationError(f"image size {w}x{h} is invalid", hint="set image_size to the camera's [width, height]")
    if expected_image_size is not None and (w, h) != tuple(expected_image_size):
        raise CalibrationError(
            f"marks were clicked on a {w}x{h} image but the camera records {expected_image_size[0]}x{expected_image_size[1]}",
            hint="click the marks on a frame grabbed at the recording resolution",
        )
    u, v = marks.image_px[:, 0], marks.image_px[:, 1]
    outside = np.flatnonzero((u < 0) | (v < 0) | (u > w - 1) | (v > h - 1))
    if len(outside):
        raise CalibrationError(
            f"{len(outside)} mark(s) lie outside the {w}x{h} image (first: mark {int(outside[0])} at {marks.image_px[outside[0]].tolist()})",
            hint="check the image_px values and the image_size",
        )
    for name, pts in (("court", marks.court_mm), ("image", marks.image_px)):
        c = pts - pts.mean(axis=0)
        s = np.linalg.svd(c, compute_uv=False)
        if s[0] <= 0 or s[-1] / s[0] < 1e-3:
            raise CalibrationError(f"the marks are collinear in the {name}", hint="add marks off the line (across the court too)")
    if marks.K is not None and (marks.K[0, 0] <= 0 or marks.K[1, 1] <= 0):
        raise CalibrationError("intrinsics K has a non-positive focal length", hint="recalibrate the intrinsics")


def _focal_from_homography(Hm: np.ndarray, cx: float, cy: float) -> float | None:
    """Zhang's single-view constraints with a known principal point and square pixels."""
    T = np.array([[1, 0, -cx], [0, 1, -cy], [0, 0, 1.0]])
    G = T @ Hm
    h1, h2 = G[:, 0], G[:, 1]
    # rows: a * (1/f²) + b = 0
    a = np.array([h1[0] * h2[0] + h1[1] * h2[1], h1[0] ** 2 + h1[1] ** 2 - h2[0] ** 2 - h2[1] ** 2])
    b = np.array([h1[2] * h2[2], h1[2] ** 2 - h2[2] ** 2])
    denom = float(a @ a)
    if denom <= 0:
        return None
    w = -float(a @ b) / denom  # 1/f²
    if w <= 0:
        return None
    return 1.0 / math.sqrt(w)


# --------------------------------------------------------------------------- calibration
def calibrate_from_marks(
    marks: Marks,
    K: np.ndarray | None = None,
    dist: np.ndarray | None = None,
    refine: Sequence[str] | None = None,
    max_rms_px: float = DEFAULT_MAX_RMS_PX,
    expected_image_size: tuple[int, int] | None = None,
) -> Calibration:
    """Court pose (and optionally focal length / distortion) from court marks.

    `refine`: intrinsic parameters to refine on the marks, among REFINABLE. Default: ("f", "k1")
    when there are at least 12 marks (a single tilted plane pins the focal length and the main
    radial term), else nothing.
    """
    _check_marks(marks, expected_image_size)
    w, h = marks.image_size
    n = len(marks.court_mm)
    K = marks.K if K is None else np.asarray(K, float)
    dist = marks.dist if dist is None else np.asarray(dist, float)
    obj = np.column_stack([marks.court_mm, np.zeros(n)]).astype(np.float64)
    img = marks.image_px.astype(np.float64)
    if K is None:
        Hm, _ = cv2.findHomography(marks.court_mm, img, 0)
        if Hm is None:
            raise CalibrationError("cannot fit a homography to the marks", hint="check that the marks are not mixed up")
        f = _focal_from_homography(Hm, (w - 1) / 2.0, (h - 1) / 2.0) or float(max(w, h))
        K = np.array([[f, 0, (w - 1) / 2.0], [0, f, (h - 1) / 2.0], [0, 0, 1.0]])
        dist = np.zeros(5)
    dist = _dist5(dist)
    if refine is None:
        refine = ("f", "k1") if n >= 12 else ()
    refine = tuple(r for r in REFINABLE if r in refine)
    if n < 6 + 2 * len(refine):
        refine = ()

    ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        raise CalibrationError("solvePnP found no camera pose for these marks", hint="check the marks' correspondence")
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, dist, rvec, tvec)

    K0, d0 = K.copy(), dist.copy()

    def resid(p: np.ndarray) -> np.ndarray:
        r, t, Kp, dp = _unpack(p, K0, d0, refine)
        uv, _ = cv2.projectPoints(obj, r, t, Kp, dp)
        return (uv.reshape(-1, 2) - img).ravel()

    def jac(p: np.ndarray) -> np.ndarray:
        r, t, Kp, dp = _unpack(p, K0, d0, refine)
        _, J = cv2.projectPoints(obj, r, t, Kp, dp)
        return _jac_columns(J, K0, refine)

    p0 = _pack(rvec, tvec, K0, d0, refine)
    sol = least_squares(resid, p0, jac=jac, method="lm", x_scale="jac")
    p = sol.x
    rvec, tvec, K, dist = _unpack(p, K0, d0, refine)
    if K[0, 0] <= 0 or abs(dist[0]) > 2.0:
        raise CalibrationError("intrinsic refinement diverged", hint="give measured intrinsics or more marks spread over the image")
    r = sol.fun.reshape(-1, 2)
    rms_px = float(np.sqrt(np.mean(np.sum(r**2, axis=1))))
    dof = max(2 * n - len(p), 1)
    sigma2 = float(np.sum(sol.fun**2) / dof)
    J = sol.jac
    try:
        cov = sigma2 * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        cov = sigma2 * np.linalg.pinv(J.T @ J)
    cal = Calibration(
        K=K, dist=dist, rvec=rvec, tvec=tvec, image_size=(w, h), rms_px=rms_px, rms_mm=float("nan"),
        created=time.strftime("%Y-%m-%dT%H:%M:%S%z"), refined=refine, param_cov=cov,
        marks_court_mm=marks.court_mm.copy(), marks_image_px=marks.image_px.copy(),
    )
    back = cal.image_to_court(img)
    cal.rms_mm = float(np.sqrt(np.mean(np.sum((back - marks.court_mm) ** 2, axis=1))))
    if cal.camera_center_mm[2] <= 0:
        raise CalibrationError("the solved camera is below the court plane", hint="check the sign convention of the marks (z up, y towards OUT)")
    if rms_px > max_rms_px:
        worst = int(np.argmax(np.sum(r**2, axis=1)))
        raise CalibrationError(
            f"reprojection error {rms_px:.2f} px is above the {max_rms_px:g} px limit (worst: mark {worst}, {np.hypot(*r[worst]):.1f} px)",
            hint="re-click the worst marks or check their court coordinates",
        )
    log_event(log, "calibrated", marks=n, rms_px=round(rms_px, 3), rms_mm=round(cal.rms_mm, 2), refined=",".join(refine) or "-")
    return cal


def sample_calibrations(cal: Calibration, n: int, rng: np.random.Generator) -> list[Calibration]:
    """Calibrations drawn from the parameter covariance (Monte Carlo over mark noise)."""
    if cal.param_cov is None:
        return [cal] * n
    L = np.linalg.cholesky(cal.param_cov + 1e-18 * np.eye(len(cal.param_cov)))
    p0 = cal.params()
    return [cal.with_params(p0 + L @ rng.standard_normal(len(p0))) for _ in range(n)]


# --------------------------------------------------------------------------- intrinsics
@dataclass(frozen=True)
class BoardSpec:
    kind: str  # "chessboard" | "charuco"
    cols: int  # inner corners (chessboard) or squares (charuco) along x
    rows: int
    square_mm: float
    marker_mm: float = 0.0
    dictionary: str = "DICT_4X4_50"


def parse_board(text: str) -> BoardSpec:
    """`chessboard:9x6:25mm` (inner corners) or `charuco:7x5:30mm:22mm[:DICT_4X4_50]` (squares)."""
    m = re.fullmatch(r"(chessboard|charuco):(\d+)x(\d+):([0-9.]+)(?:mm)?(?::([0-9.]+)(?:mm)?)?(?::(DICT_\w+))?", text.strip())
    if not m:
        raise CalibrationError(f"cannot read board {text!r}", hint="write chessboard:9x6:25mm or charuco:7x5:30mm:22mm")
    kind, cols, rows, sq, mk, dic = m.groups()
    if kind == "charuco" and not mk:
        raise CalibrationError("a ChArUco board needs its marker size", hint="write charuco:7x5:30mm:22mm")
    return BoardSpec(kind, int(cols), int(rows), float(sq), float(mk or 0.0), dic or "DICT_4X4_50")


@dataclass
class Intrinsics:
    K: np.ndarray
    dist: np.ndarray
    rms_px: float
    image_size: tuple[int, int]
    views_used: int


def _board_points(img: np.ndarray, board: BoardSpec) -> tuple[np.ndarray, np.ndarray] | None:
    gray = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    if board.kind == "chessboard":
        ok, corners = cv2.findChessboardCorners(gray, (board.cols, board.rows))
        if not ok:
            return None
        corners = cv2.cornerSubPix(gray, corners, (5, 5), (-1, -1), (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 40, 1e-3))
        grid = np.mgrid[0 : board.cols, 0 : board.rows].T.reshape(-1, 2) * board.square_mm
        obj = np.column_stack([grid, np.zeros(len(grid))]).astype(np.float32)
        return obj, corners.reshape(-1, 2).astype(np.float32)
    aruco = cv2.aruco
    dictionary = aruco.getPredefinedDictionary(getattr(aruco, board.dictionary))
    cb = aruco.CharucoBoard((board.cols, board.rows), board.square_mm, board.marker_mm, dictionary)
    corners, ids, _, _ = aruco.CharucoDetector(cb).detectBoard(gray)
    if ids is None or len(ids) < 6:
        return None
    obj, imgp = cb.matchImagePoints(corners, ids)
    return obj.reshape(-1, 3).astype(np.float32), imgp.reshape(-1, 2).astype(np.float32)


def calibrate_intrinsics(images: Sequence[np.ndarray], board: BoardSpec, min_views: int = 3) -> Intrinsics:
    """K and distortion (k1, k2, p1, p2, k3) from several views of a board."""
    if not images:
        raise CalibrationError("no board images given", hint="give 10+ images of the board at various angles")
    sizes = {(im.shape[1], im.shape[0]) for im in images}
    if len(sizes) != 1:
        raise CalibrationError(f"board images have different sizes {sorted(sizes)}", hint="use images from one camera mode")
    size = sizes.pop()
    objs, imgs = [], []
    for im in images:
        found = _board_points(im, board)
        if found is not None:
            objs.append(found[0])
            imgs.append(found[1])
    if len(objs) < min_views:
        raise CalibrationError(
            f"the board was found in {len(objs)} of {len(images)} images; {min_views} needed",
            hint="check the board spec (inner corners for a chessboard) and take sharper, fuller views",
        )
    # k3 stays fixed: with a handful of views it only soaks up noise.
    rms, K, dist, _, _ = cv2.calibrateCamera(objs, imgs, size, None, None, flags=cv2.CALIB_FIX_K3)
    log_event(log, "intrinsics_calibrated", views=len(objs), rms_px=round(float(rms), 3))
    return Intrinsics(K=K, dist=np.asarray(dist, float).ravel(), rms_px=float(rms), image_size=size, views_used=len(objs))


# --------------------------------------------------------------------------- overlay
def draw_overlay(cal: Calibration, image: np.ndarray, line_width_mm: float = 50.0, grid_mm: float = 1000.0) -> np.ndarray:
    """The court model (line edges, a metre grid, the marks) drawn over a camera image (BGR)."""
    out = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if image.ndim == 2 else image.copy()
    if cal.marks_court_mm is not None and len(cal.marks_court_mm):
        lo = cal.marks_court_mm.min(axis=0) - grid_mm
        hi = cal.marks_court_mm.max(axis=0) + grid_mm
    else:
        lo, hi = np.array([-2000.0, -3000.0]), np.array([10000.0, 3000.0])

    def poly(pts: np.ndarray, color: tuple[int, int, int], thick: int) -> None:
        uv = cal.project(np.column_stack([pts, np.zeros(len(pts))]))
        cam = (cal.R @ np.column_stack([pts, np.zeros(len(pts))]).T + cal.tvec.reshape(3, 1))[2]
        uv = uv[cam > 0]
        if len(uv) >= 2:
            cv2.polylines(out, [np.round(uv * 16).astype(np.int32)], False, color, thick, cv2.LINE_AA, shift=4)

    xs = np.linspace(lo[0], hi[0], 200)
    ys = np.linspace(lo[1], hi[1], 200)
    for gy in np.arange(math.floor(lo[1] / grid_mm) * grid_mm, hi[1] + 1, grid_mm):
        poly(np.column_stack([xs, np.full_like(xs, gy)]), (90, 90, 90), 1)
    for gx in np.arange(math.floor(lo[0] / grid_mm) * grid_mm, hi[0] + 1, grid_mm):
        poly(np.column_stack([np.full_like(ys, gx), ys]), (90, 90, 90), 1)
    poly(np.column_stack([xs, np.zeros_like(xs)]), (0, 0, 255), 2)
    poly(np.column_stack([xs, np.full_like(xs, -line_width_mm)]), (0, 255, 255), 2)
    if cal.marks_court_mm is not None:
        proj = cal.project(np.column_stack([cal.marks_court_mm, np.zeros(len(cal.marks_court_mm))]))
        for clicked, p in zip(cal.marks_image_px, proj):
            cv2.circle(out, tuple(int(round(c)) for c in clicked), 5, (0, 255, 0), 1, cv2.LINE_AA)
            cv2.drawMarker(out, tuple(int(round(c)) for c in p), (255, 0, 255), cv2.MARKER_CROSS, 7, 1)
    cv2.putText(out, f"RMS {cal.rms_px:.2f} px = {cal.rms_mm:.1f} mm on court", (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 255, 0), 1, cv2.LINE_AA)
    return out


def pose_look_at(camera_mm: Sequence[float], target_mm: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """rvec, tvec of a camera at `camera_mm` looking at `target_mm` with the court's z up (image v down)."""
    c = np.asarray(camera_mm, float)
    fwd = np.asarray(target_mm, float) - c
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    if np.linalg.norm(right) < 1e-9:  # looking straight up or down: any heading will do
        right = np.array([1.0, 0.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    R = np.vstack([right, down, fwd])  # rows: camera x, y, z axes in court coordinates
    return cv2.Rodrigues(R)[0].ravel(), (-R @ c).ravel()
