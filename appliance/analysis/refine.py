"""Sub-pixel ball centre and radius from one frame and its temporal background.

The background is the median of neighbouring frames (the ball has moved on, the court has not).
The centre is the centroid of the background-subtracted signal (in the ball's polarity) over the
blob around the seed: for a ball blurred at constant velocity that centroid is the mid-exposure
position, which is what the frame timestamp means. The radius comes from the blob's second moments:
across the motion the intensity profile of a disc swept along a line is still the disc's chord
profile, whose variance is r²/4, so r = 2·sqrt(λ_min) holds blurred or not.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, Iterable, Mapping, Sequence

import cv2
import numpy as np

from appliance.errors import UsageError
from appliance.log import log_event

if TYPE_CHECKING:  # the tracker imports the detector, which imports this module
    from appliance.analysis.fitpool import FitPool
    from appliance.analysis.tracker import Track, TrackPoint

log = logging.getLogger("courtside.analysis.refine")

NEAR_MARGIN_PX = 0.75  # _sphere_basis_many evaluates the pixels within this of a swept outline
BACKGROUND_OFFSETS = (-4, -2, 2, 4)  # far enough that a moving ball has left its own footprint


@dataclass(frozen=True)
class Refined:
    u: float
    v: float
    radius_px: float
    contrast: float  # peak background-subtracted signal, grey levels
    snr: float  # contrast over the local noise
    u_bright: float = 0.0  # contrast-weighted centroid: pulled towards the lit side of the ball
    v_bright: float = 0.0


def background_indices(index: int, n_frames: int, offsets: Sequence[int] = BACKGROUND_OFFSETS) -> list[int]:
    """Neighbour frames for the temporal median; near the ends the missing side is mirrored."""
    out: list[int] = []
    for off in offsets:
        j = index + off
        if not 0 <= j < n_frames:
            j = index - off
        if 0 <= j < n_frames and j != index and j not in out:
            out.append(j)
    return out


def _patch(img: np.ndarray, x0: int, y0: int, size: int) -> np.ndarray:
    """size×size float32 patch with top-left (x0, y0), edges replicated outside the image."""
    h, w = img.shape[:2]
    xs = np.clip(np.arange(x0, x0 + size), 0, w - 1)
    ys = np.clip(np.arange(y0, y0 + size), 0, h - 1)
    return img[np.ix_(ys, xs)].astype(np.float32)


def refine_center(
    frames: Sequence[np.ndarray],
    index: int,
    u0: float,
    v0: float,
    half_size: int = 16,
    min_snr: float = 4.0,
) -> Refined | None:
    """Refine a seed (u0, v0) in frames[index]; None when no blob stands out of the background."""
    size = 2 * half_size + 1
    x0 = int(round(u0)) - half_size
    y0 = int(round(v0)) - half_size
    cur = _patch(frames[index], x0, y0, size)
    nb = background_indices(index, len(frames))
    if not nb:
        return None
    bg = np.median(np.stack([_patch(frames[j], x0, y0, size) for j in nb]), axis=0)
    diff = cur - bg
    # Noise from the median absolute deviation: robust to the ball occupying part of the patch.
    noise = max(1.4826 * float(np.median(np.abs(diff - np.median(diff)))), 0.5)
    smooth = cv2.GaussianBlur(diff, (5, 5), 1.0)
    c = half_size
    core = smooth[c - 4 : c + 5, c - 4 : c + 5]
    iy, ix = np.unravel_index(int(np.argmax(np.abs(core))), core.shape)
    sign = 1.0 if core[iy, ix] >= 0 else -1.0  # a ball may be darker than the court
    sig = sign * diff
    peak = float(sign * smooth[c - 4 + iy, c - 4 + ix])
    if peak < min_snr * noise:
        return None
    # The blob: pixels above a threshold connected to the peak, grown by 2 px to keep the soft rim.
    thr = max(0.3 * peak, 2.5 * noise)
    mask = (sign * smooth > thr).astype(np.uint8)
    n, labels = cv2.connectedComponents(mask, connectivity=8)
    lab = labels[c - 4 + iy, c - 4 + ix]
    if lab == 0:
        return None
    blob = (labels == lab).astype(np.uint8)
    blob = cv2.dilate(blob, np.ones((5, 5), np.uint8))
    ys, xs = np.mgrid[0:size, 0:size].astype(np.float64)
    # Centre from the silhouette, not the brightness: a lit ball is brighter on top, and on a
    # textured court the contrast varies across it. Each pixel's signal over the strongest signal
    # next to it (3×3 max) is ≈ its coverage: ≈1 inside whatever the shading, a ramp at the rim.
    pos = np.where(blob > 0, np.maximum(sig, 0.0), 0.0).astype(np.float32)
    level = float(np.percentile(pos[blob > 0], 90))
    # The floor keeps noise around the ball from counting as covered.
    local = np.maximum(cv2.dilate(pos, np.ones((3, 3), np.uint8)), max(0.35 * level, 3.0 * noise))
    cover = np.minimum(pos / local, 1.0)
    total = float(cover.sum())
    if total <= 0:
        return None
    cx = float((cover * xs).sum() / total)
    cy = float((cover * ys).sum() / total)
    # Radius from the second moments of the coverage weighted by contrast over the ball's level
    # (the chord profile across the motion has variance r²/4, blurred or not).
    core_px = (sign * cur)[blob > 0]
    ball_level = sign * float(np.percentile(core_px, 90))
    span = sign * (ball_level - bg)
    wr = np.where(span > 3.0 * noise, sig / np.maximum(span, 1e-6), sig / max(peak, 1e-6))
    w = np.where(blob > 0, np.clip(wr, 0.0, 1.5), 0.0)
    tw = float(w.sum())
    if tw <= 0:
        return None
    mx = float((w * xs).sum() / tw)
    my = float((w * ys).sum() / tw)
    dx, dy = xs - mx, ys - my
    cxx = float((w * dx * dx).sum() / tw)
    cyy = float((w * dy * dy).sum() / tw)
    cxy = float((w * dx * dy).sum() / tw)
    lam_min = 0.5 * (cxx + cyy) - math.sqrt(0.25 * (cxx - cyy) ** 2 + cxy * cxy)
    radius = 2.0 * math.sqrt(max(lam_min, 0.0))
    return Refined(u=x0 + cx, v=y0 + cy, radius_px=radius, contrast=peak, snr=peak / noise,
                   u_bright=x0 + mx, v_bright=y0 + my)


# --------------------------------------------------------------------------- model fit on a track
@dataclass(frozen=True)
class SphereFitParams:
    margin_px: int = 4  # patch border beyond the swept ball
    time_step_px: float = 1.0  # the exposure is sampled every this many px of travel
    max_shift_px: float = 3.0  # a fit farther than this from its start caught something else: keep the start
    radius_gain: float = 1.15  # start radius = detection radius × this (second moments underestimate shaded balls)
    min_radius_px: float = 0.8
    free_blur_ratio: float = 0.35  # velocities before/after differing by this share: the blur is fitted too
    robust_sigma: float = 3.0  # pixels whose residual exceeds this many σ are down-weighted (a limb, a shadow)
    min_explained: float = 100.0  # noise variances of signal a fit must remove (pure noise gives ~12 with 12
    # parameters, a textured empty court up to ~60; real balls of the accuracy bench 380 and more)
    shading_order: int = 2  # 1: brightness linear in the normal; 2: quadratic (Lambertian under any light)
    xtol: float = 1e-3  # scipy's stopping rules on the offsets (≈ px) ...
    ftol: float = 1e-4
    max_nfev: int = 100  # ... and its evaluation budget (the reweighted round: reweighted_nfev)
    reweighted_nfev: int = 12
    radius_every: int = 3  # the free-radius fit on every this many points (the radius changes smoothly)
    light: bool = True  # shade with the clip's own light (estimate_light) in the final fits
    light_min_radius_px: float = 3.5  # balls this large show their shading (the light is judged on them)
    shadow_frames: int = 2  # points within this many frames of the bounce fit the ball's shadow too ...
    shadow_gain: float = 0.05  # ... kept when it removes this share of the residual left without it
    # The fixed-radius fit has a second minimum about a blur length along the motion from the true
    # centre (towards the ball's lit side), and a start there (a detection pulled by the lit side)
    # falls into it. Near the contact, where the centres decide the call, the final fit is run
    # again from second_start_px along the blur on the same pixels (away from the lit side where the
    # clip's light is known, else both ways: Refinement._second_start_signs); one wins where it
    # removes second_start_chi2 more noise variances and its residual is at most
    # second_start_rms_ratio × the track's median: a fit that explains its patch no better than
    # that (a line edge or a player the sphere cannot follow) is a poor judge of where the ball is.
    second_start_px: float = 2.0  # 0: no second starts
    second_start_frames: int = 3  # the centres that decide the contact (5: no more gain on the dev seeds, 2x the cost)
    second_start_chi2: float = 30.0
    second_start_rms_ratio: float = 1.25


@dataclass(frozen=True)
class SphereFit:
    u: float
    v: float
    radius_px: float
    blur_u_px: float
    blur_v_px: float
    rms: float  # residual grey levels
    explained: float  # squared residual the sphere removes, in units of the noise variance
    ok: bool


@dataclass(frozen=True)
class OutlineGeometry:
    """How a pinhole camera draws a sphere off its axis: an ellipse stretched along the radial
    direction e (from the principal point), semi-axes r·secθ across and r·sec²θ along it, its
    centre tanθ·(r·secθ)²/f farther out than the projected centre (r = f·tan of the angular
    radius, the on-axis image radius)."""

    ex: float = 1.0
    ey: float = 0.0
    sec: float = 1.0  # secθ of the ray through the ball
    tan_over_f: float = 0.0  # tanθ / f, 1/px
    ray: tuple[float, float, float] = (0.0, 0.0, 1.0)  # unit ray to the ball, camera axes (x right, y down)

    @classmethod
    def at(cls, u: float, v: float, focal_px: float | None, principal_px: tuple[float, float] | None) -> "OutlineGeometry":
        if not focal_px or principal_px is None:
            return cls()
        dx, dy = u - principal_px[0], v - principal_px[1]
        rho = math.hypot(dx, dy)
        if rho < 1e-6:
            return cls()
        tan = rho / focal_px
        n = math.sqrt(1.0 + tan * tan)
        return cls(dx / rho, dy / rho, n, tan / focal_px, (dx / focal_px / n, dy / focal_px / n, 1.0 / n))

    def normal_frame(self) -> np.ndarray:
        """(3, 3) rows: the camera-axes directions of the image-normal components (nx, ny, nz),
        nz pointing back along the ray towards the camera. Read-only (shared: a fit asks for it
        at every evaluation of its model)."""
        return _normal_frame(self.ray)


@functools.lru_cache(maxsize=1024)
def _normal_frame(ray: tuple[float, float, float]) -> np.ndarray:
    c = np.asarray(ray, float)
    ex = np.array([1.0, 0.0, 0.0]) - c[0] * c
    ex /= np.linalg.norm(ex)
    ey = np.cross(c, ex)  # completes a right-handed frame with y down, as the image
    frame = np.stack([ex, ey, -c])
    frame.flags.writeable = False
    return frame


def _sample_count(bu: float, bv: float, step_px: float) -> int:
    """Sample times over the exposure: one per step_px of the centre's travel."""
    return max(1, int(math.ceil(math.hypot(bu, bv) / step_px)))


def _sphere_samples(xs: np.ndarray, ys: np.ndarray, u: float, v: float, r: float, bu: float, bv: float,
                    step_px: float, geom: OutlineGeometry) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Coverage and image-axes normal (nx, ny, nz), each (k, P), of a sphere's image at the k
    sample times of the exposure, its centre moving from (u, v) − b/2 to (u, v) + b/2.
    Anti-aliased by each pixel's signed distance to the outline (area coverage to first order),
    so the model is smooth in u, v, r."""
    one = [np.array([float(x)]) for x in (u, v, r, bu, bv)]
    cov, nx, ny, nz = _sphere_samples_many(xs, ys, *one, _sample_count(bu, bv, step_px), geom)
    return cov[0], nx[0], ny[0], nz[0]


def _sphere_samples_many(xs: np.ndarray, ys: np.ndarray, u: np.ndarray, v: np.ndarray, r: np.ndarray, bu: np.ndarray,
                         bv: np.ndarray, k: int, geom: OutlineGeometry,
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """_sphere_samples of m spheres at once (u … bv each (m,), k sample times for all): each (m, k, P)."""
    s = (np.arange(k) + 0.5) / k - 0.5
    a_t = r * geom.sec
    a_r = a_t * geom.sec
    off = geom.tan_over_f * a_t * a_t
    ex, ey = geom.ex, geom.ey
    dx = xs - ((u + off * ex)[:, None] + s * bu[:, None])[:, :, None]
    dy = ys - ((v + off * ey)[:, None] + s * bv[:, None])[:, :, None]
    a_r, a_t = a_r[:, None, None], a_t[:, None, None]
    # The arithmetic of the plain expressions, in place: the arrays are a few thousand elements,
    # where allocating the temporaries costs as much as the arithmetic.
    pr = dx * ex  # normalised ellipse coordinates: radial, tangential
    pr += dy * ey
    pr /= a_r
    pt = dy * ex
    pt -= dx * ey
    pt /= a_t
    rho = pr * pr
    rho += np.multiply(pt, pt, out=dx)
    np.sqrt(rho, out=rho)
    rho += 1e-9
    grad = np.divide(pr, a_r, out=dx)  # |∇ρ| in 1/px
    grad *= grad
    g2 = np.divide(pt, a_t, out=dy)
    g2 *= g2
    grad += g2
    np.sqrt(grad, out=grad)
    grad /= rho
    np.maximum(grad, 1e-6, out=grad)
    cov = np.subtract(1.0, rho)
    cov /= grad
    cov += 0.5
    np.maximum(cov, 0.0, out=cov)
    np.minimum(cov, 1.0, out=cov)
    nx = pr * ex  # the sphere's normal seen in the image axes
    nx -= np.multiply(pt, ey, out=dx)
    ny = np.multiply(pr, ey, out=pr)
    ny += np.multiply(pt, ex, out=dy)
    nz = np.multiply(rho, rho, out=rho)
    np.subtract(1.0, nz, out=nz)
    np.maximum(nz, 0.0, out=nz)
    np.sqrt(nz, out=nz)
    return cov, nx, ny, nz


def _shading_terms(samples: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray], order: int, geom: OutlineGeometry,
                   light: np.ndarray | None) -> np.ndarray:
    """Exposure-averaged coverage × shading terms, (4, P) for order 1 (1, nx, ny, nz), (9, P) for
    order 2 (the quadratic terms too: a Lambertian sphere under a distant light is close to second
    order in its normal, Ramamoorthi & Hanrahan 2001), (5, P) with a known light. Samples of m
    spheres ((m, k, P) each, from _sphere_samples_many) give (m, terms, P)."""
    cov, nx, ny, nz = samples
    if cov.ndim == 2:
        return _shading_terms((cov[None], nx[None], ny[None], nz[None]), order, geom, light)[0]
    n_terms = 5 if light is not None else 9 if order >= 2 else 4
    terms = np.empty((cov.shape[0], n_terms) + cov.shape[1:])  # (m, terms, k, P), written in place
    terms[:, 0] = cov
    for j, n in enumerate((nx, ny, nz), start=1):
        np.multiply(cov, n, out=terms[:, j])
    if light is not None:
        # Lambertian under a known distant light: the clamped cosine (the terminator), which a
        # low-order polynomial in the normal can only approximate; the linear terms carry the
        # sky's and the court's diffuse light
        F = geom.normal_frame() @ np.asarray(light, float)  # the light in (nx, ny, nz) components
        lit = np.multiply(nx, F[0], out=terms[:, 4])
        lit += ny * F[1]
        lit += nz * F[2]
        np.maximum(lit, 0.0, out=lit)
        lit *= cov
    elif order >= 2:  # cov·nx·ny, cov·nx·nz, cov·ny·nz, cov·nx², cov·ny²
        for j, (c, n) in enumerate(((1, ny), (1, nz), (2, nz), (1, nx), (2, ny)), start=4):
            np.multiply(terms[:, c], n, out=terms[:, j])
    return terms.mean(axis=2)


def _sphere_basis_many(xs: np.ndarray, ys: np.ndarray, u: np.ndarray, v: np.ndarray, r: np.ndarray, bu: np.ndarray,
                       bv: np.ndarray, step_px: float, order: int = 2, geom: OutlineGeometry = OutlineGeometry(),
                       light: np.ndarray | None = None) -> np.ndarray:
    """The model's basis of m spheres at once (u … bv each (m,)): (m, terms, P), the
    _shading_terms of their _sphere_samples. The finite-difference Jacobian of a fit asks for the
    model at several nearby parameters together: one numpy pass over them saves the per-call
    overhead of one pass each (the arithmetic itself stays).

    Only the pixels the swept balls can cover are evaluated (the rest of the square patch is zero
    in every term): a third to a half of them, and the same basis, at a fraction of the cost."""
    a = r * geom.sec * geom.sec  # the outline's long semi-axis
    off = geom.tan_over_f * (r * geom.sec) ** 2
    cu, cv = u + off * geom.ex, v + off * geom.ey
    # distance of each pixel to the centre's path over the exposure (a segment)
    blen2 = bu * bu + bv * bv
    px, py = xs - cu[:, None], ys - cv[:, None]
    moving = blen2 > 1e-12
    t = np.clip((px * bu[:, None] + py * bv[:, None]) / np.where(moving, blen2, 1.0)[:, None], -0.5, 0.5)
    t = np.where(moving[:, None], t, 0.0)
    px, py = px - t * bu[:, None], py - t * bv[:, None]
    # A pixel ≥ 0.5 px beyond the outline has zero coverage (its first-order distance, which the
    # coverage uses, is at least the Euclidean one beyond the long semi-axis): what no sphere
    # reaches is zero in all terms. 0.75 px keeps a margin over that bound.
    near = (px * px + py * py <= ((a + NEAR_MARGIN_PX) ** 2)[:, None]).any(axis=0)

    every = bool(near.all())
    x_in, y_in = (xs, ys) if every else (xs[near], ys[near])

    def basis(sel: slice | np.ndarray, k: int) -> np.ndarray:
        inner = _shading_terms(_sphere_samples_many(x_in, y_in, u[sel], v[sel], r[sel], bu[sel], bv[sel], k, geom),
                               order, geom, light)
        if every:
            return inner
        terms = np.zeros(inner.shape[:2] + (len(xs),))
        terms[:, :, near] = inner
        return terms

    ks = np.array([_sample_count(b0, b1, step_px) for b0, b1 in zip(bu.tolist(), bv.tolist())])
    if (ks == ks[0]).all():  # nearly always: the sets differ by finite-difference steps
        return basis(slice(None), int(ks[0]))
    out: np.ndarray | None = None
    for k in np.unique(ks):
        sel = np.flatnonzero(ks == k)
        terms = basis(sel, int(k))
        if out is None:
            out = np.empty((len(u),) + terms.shape[1:])
        out[sel] = terms
    assert out is not None
    return out


def _patch_half(r0: float, blur_uv: tuple[float, float], margin_px: int, geom: OutlineGeometry) -> int:
    """Half the side of the square patch around a ball of radius r0 smeared by blur_uv."""
    return int(math.ceil(r0 * 1.3 * geom.sec**2 + 0.5 * max(abs(blur_uv[0]), abs(blur_uv[1])) + margin_px))


def _patch_inside(shape: tuple[int, ...], u0: float, v0: float, half: int) -> bool:
    """Whether the whole patch around (u0, v0) lies inside an image of `shape`."""
    x0, y0 = int(round(u0)) - half, int(round(v0)) - half
    return x0 >= 0 and y0 >= 0 and x0 + 2 * half < shape[1] and y0 + 2 * half < shape[0]


def _patch_data(frames: Sequence[np.ndarray], index: int, u0: float, v0: float, r0: float, blur_uv: tuple[float, float],
                margin_px: int, geom: OutlineGeometry) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """Pixel coordinates, frame − background and background (flat float64) of the patch around a ball."""
    half = _patch_half(r0, blur_uv, margin_px, geom)
    size = 2 * half + 1
    x0, y0 = int(round(u0)) - half, int(round(v0)) - half
    nb = background_indices(index, len(frames))
    if not nb:
        return None
    cur = _patch(frames[index], x0, y0, size).ravel().astype(np.float64)
    bg = np.median(np.stack([_patch(frames[j], x0, y0, size) for j in nb]), axis=0).ravel().astype(np.float64)
    gy, gx = np.mgrid[y0 : y0 + size, x0 : x0 + size]
    gx, gy = gx.ravel(), gy.ravel()
    h, w = frames[index].shape[:2]
    inside = (gx >= 0) & (gx < w) & (gy >= 0) & (gy < h)
    if not inside.all():
        # A ball at the border: only the pixels the camera saw. The replicated edge _patch pads
        # with would look like the ball smeared outwards and pull the fit's centre (1-3 px).
        if inside.sum() < size:
            return None
        gx, gy, cur, bg = gx[inside], gy[inside], cur[inside], bg[inside]
    return gx.astype(np.float64), gy.astype(np.float64), cur - bg, bg


def _sphere_directions(n: int) -> np.ndarray:
    """(n, 3) unit vectors spread evenly over the sphere (Fibonacci lattice)."""
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    phi = k * math.pi * (3.0 - math.sqrt(5.0))
    rr = np.sqrt(1.0 - z * z)
    return np.column_stack([rr * np.cos(phi), rr * np.sin(phi), z])


@dataclass(frozen=True)
class LightJob:
    """One ball's part of estimate_light: its cut-out pixels, its fit and the candidate lights."""

    data: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
    fit: "SphereFit"
    geom: OutlineGeometry
    time_step_px: float
    lights: np.ndarray  # (m, 3) camera axes


def light_costs(job: LightJob) -> np.ndarray:
    """The cost of each candidate light (m, 3) on one ball at once: a uniform ambient term and the
    clamped cosine of every candidate (a Lambertian ball under one distant light and the diffuse
    rest), solved by batched normal equations, in the ball's own noise units. The ball's samples
    are computed again for each lattice (coarse, then fine): a job is all a worker process sees,
    and the samples cost ~4 % of the coarse lattice (~4 ms).

    The light-free part is the ambient term alone, not the fits' first-order terms (1, nx, ny,
    nz): those are a linear shading of any direction, which absorbs most of what the candidate's
    cosine explains on a 4-5 px ball, and leaves only its terminator to tell the directions
    apart. With them the estimate on 40 begira clips lay a median 96° from the true light (no
    better than none); with the ambient alone, 9°."""
    xs, ys, d, bg = job.data
    f, g, Ls = job.fit, job.geom, job.lights
    cov, nx, ny, nz = _sphere_samples(xs, ys, f.u, f.v, f.radius_px, f.blur_u_px, f.blur_v_px, job.time_step_px, g)
    # Only where the ball covers a pixel do the terms differ from zero: the candidates' terms are
    # computed there, and the residual elsewhere is the target itself.
    on = (cov > 0.0).any(axis=0)
    cov, nx, ny, nz = cov[:, on], nx[:, on], ny[:, on], nz[:, on]
    ambient = cov.mean(axis=0)[None]  # (1, P_on): what no light direction changes
    target = d.copy()
    target[on] += ambient[0] * bg[on]
    F = Ls @ g.normal_frame().T  # each light in (nx, ny, nz) components, (m, 3)
    cosine = F[:, 0, None, None] * nx
    cosine += F[:, 1, None, None] * ny
    cosine += F[:, 2, None, None] * nz
    np.maximum(cosine, 0.0, out=cosine)
    cosine *= cov
    lit = cosine.mean(axis=1)  # (m, P_on)
    A = np.concatenate([np.broadcast_to(ambient, (len(Ls),) + ambient.shape), lit[:, None]], axis=1)  # (m, 2, P_on)
    G = A @ A.transpose(0, 2, 1) + 1e-9 * np.eye(2)
    t_on = target[on]
    coef = np.linalg.solve(G, (A @ t_on)[..., None])[..., 0]  # (m, 5)
    r = np.broadcast_to(target, (len(Ls), len(target))).copy()
    r[:, on] = t_on - np.einsum("mk,mkp->mp", coef, A)
    return np.einsum("mp,mp->m", r, r) / np.maximum(np.median(np.abs(r), axis=1) ** 2, 0.25)


def estimate_light(frames: Sequence[np.ndarray], fits: Sequence[tuple[int, "SphereFit", OutlineGeometry]],
                   params: "SphereFitParams", n_points: int = 6, run: Callable[..., Iterable[np.ndarray]] = map,
                   up: np.ndarray | None = None) -> np.ndarray | None:
    """The light's direction (camera axes, towards the light) that best explains the shading of
    the largest well-fitted balls of a track (one light for the whole clip: the camera and the
    floodlights do not move). A coarse lattice, then a finer one around its best; None when too few
    balls are large enough to show their shading. `run` maps light_costs over the balls (a
    FitPool's map puts them on several cores). `up` (camera axes: the court's vertical, from the
    calibration) keeps the candidates above the court's plane: a light from below was the
    estimate's gross failure on the renders before e0462ea (2 of 20 begira clips, ~110° off; on
    the corrected renders none of the 20, with or without `up`), and a real court may mislead the
    search as those renders did."""
    def whole(index: int, f: "SphereFit", g: OutlineGeometry) -> bool:  # a ball cut by the border shows too little shading
        return _patch_inside(frames[index].shape, f.u, f.v, _patch_half(f.radius_px, (f.blur_u_px, f.blur_v_px),
                                                                         params.margin_px, g))

    good = sorted([f for f in fits if f[1].ok and f[1].radius_px >= params.light_min_radius_px and whole(*f)],
                  key=lambda f: -f[1].radius_px)[:n_points]
    if len(good) < 3:
        return None
    balls = []
    for index, f, g in good:
        pd = _patch_data(frames, index, f.u, f.v, f.radius_px, (f.blur_u_px, f.blur_v_px), params.margin_px, g)
        if pd is not None:
            balls.append((pd, f, g))
    if len(balls) < 3:
        return None

    def costs(Ls: np.ndarray) -> np.ndarray:
        total = np.zeros(len(Ls))
        for c in run(light_costs, [LightJob(pd, f, g, params.time_step_px, Ls) for pd, f, g in balls]):
            total += c  # in the balls' order, whichever core computed each
        return total

    coarse = _sphere_directions(96)
    if up is not None:  # sun and floodlights shine from above the court (sin 3°)
        u_hat = np.asarray(up, float) / np.linalg.norm(up)
        coarse = coarse[coarse @ u_hat > 0.05]
    best = coarse[int(np.argmin(costs(coarse)))]
    # a finer lattice within ~15° of the coarse best
    fine = _sphere_directions(600)
    fine = fine[fine @ best > math.cos(math.radians(15.0))]
    if up is not None:
        fine = fine[fine @ u_hat > 0.05]
    cands = np.vstack([best[None], fine])
    return cands[int(np.argmin(costs(cands)))]


def fit_sphere(
    frames: Sequence[np.ndarray],
    index: int,
    u0: float,
    v0: float,
    r0: float,
    blur_uv: tuple[float, float],
    fit_blur: bool = False,
    fix_radius: bool = False,
    params: SphereFitParams | None = None,
    geom: OutlineGeometry = OutlineGeometry(),
    shadow: bool = False,
    light: np.ndarray | None = None,
) -> SphereFit:
    """Least-squares fit of a lit sphere moving linearly over the exposure to frames[index].

    Model per pixel: I = B·(1 − C) + Σ_k c_k·A_k, with B the temporal-median background, C the
    exposure-averaged coverage and A_k the coverage-weighted normal components (1, nx, ny, nz):
    brightness linear in the sphere's normal is a smooth shading term (lit top, dark underside)
    with an unknown contrast. The shading coefficients are linear and solved exactly for each
    (u, v, r[, blur]) (variable projection), so scipy only searches 3 (or 5) parameters.
    `light` (camera axes, from estimate_light) replaces the quadratic shading terms by the clamped
    cosine of a Lambertian ball under that light: the terminator a polynomial cannot follow pulled
    centres by up to ~1 px on balls lit from above and seen from above. `shadow` adds the ball's
    shadow on the court (near the bounce).
    """
    return fit_patch(FitJob.cut(frames, index, u0, v0, r0, blur_uv, params or SphereFitParams(), geom,
                                fit_blur=fit_blur, fix_radius=fix_radius, shadow=shadow, light=light))


@dataclass(frozen=True)
class FitJob:
    """One fit_sphere call with its pixels cut out (_patch_data): what a worker process needs."""

    data: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None
    u0: float
    v0: float
    r0: float
    blur_uv: tuple[float, float]
    fit_blur: bool
    fix_radius: bool
    params: SphereFitParams
    geom: OutlineGeometry
    shadow: bool
    light: np.ndarray | None

    @classmethod
    def cut(cls, frames: Sequence[np.ndarray], index: int, u0: float, v0: float, r0: float, blur_uv: tuple[float, float],
            params: SphereFitParams, geom: OutlineGeometry, fit_blur: bool = False, fix_radius: bool = False,
            shadow: bool = False, light: np.ndarray | None = None) -> "FitJob":
        """The job of fit_sphere(frames, index, …), its pixels cut out of the frames here."""
        blur = (float(blur_uv[0]), float(blur_uv[1]))
        data = _patch_data(frames, index, u0, v0, r0, blur, params.margin_px, geom)
        return cls(data, u0, v0, r0, blur, fit_blur, fix_radius, params, geom, shadow, light)


class BatchedDifferences:
    """fun and jac for scipy's least_squares from a residual function of many parameter sets at
    once (`many`: (m, n) → (m, P)): the Jacobian is the forward differences scipy itself takes for
    jac="2-point" with diff_step=rel_step (same steps, same values, so the same fit), but all n
    columns come from one call of `many` (for the sphere model, fewer numpy calls than one per
    column). scipy has no public call for its steps alone (scipy.optimize._numdiff), hence `steps`."""

    def __init__(self, many: Callable[[np.ndarray], np.ndarray], lo: Sequence[float], hi: Sequence[float],
                 rel_step: float) -> None:
        self.many, self.rel_step = many, rel_step
        self.lo, self.hi = np.asarray(lo, float), np.asarray(hi, float)
        self._last: tuple[np.ndarray, np.ndarray] | None = None  # scipy asks the Jacobian where it last evaluated

    def fun(self, x: np.ndarray) -> np.ndarray:
        res = self.many(x[None])[0]
        self._last = (x.copy(), res)
        return res

    def steps(self, x: np.ndarray) -> np.ndarray:
        """rel_step × |x|, the float64 default (√eps) where that step vanishes (x = 0), turned
        backwards, or shortened, where a bound is in the way."""
        lo, hi = self.lo, self.hi
        sign = np.where(x >= 0, 1.0, -1.0)
        h = self.rel_step * sign * np.abs(x)
        h = np.where((x + h) - x == 0, np.finfo(float).eps ** 0.5 * sign * np.maximum(1.0, np.abs(x)), h)
        lower, upper = x - lo, hi - x
        violated = ((x + h) < lo) | ((x + h) > hi)
        fitting = np.abs(h) <= np.maximum(lower, upper)
        h[violated & fitting] *= -1
        forward = (upper >= lower) & ~fitting
        h[forward] = upper[forward]
        backward = (upper < lower) & ~fitting
        h[backward] = -lower[backward]
        return h

    def jac(self, x: np.ndarray) -> np.ndarray:
        h = self.steps(x)
        if self._last is not None and np.array_equal(self._last[0], x):
            f0, F = self._last[1], self.many(x + np.diag(h))
        else:
            F = self.many(np.vstack([x[None], x + np.diag(h)]))
            f0, F = F[0], F[1:]
        dx = (x + h) - x  # the step as represented, as scipy's differences take it
        return ((F - f0) / dx[:, None]).T


def fit_patch(job: FitJob) -> SphereFit:
    """fit_sphere on pixels already cut out of the frames."""
    from scipy.optimize import least_squares

    data, u0, v0, r0, p, geom = job.data, job.u0, job.v0, job.r0, job.params, job.geom
    fit_blur, fix_radius, shadow, light = job.fit_blur, job.fix_radius, job.shadow, job.light
    bu, bv = job.blur_uv
    fail = SphereFit(u0, v0, r0, bu, bv, float("inf"), 0.0, False)
    if data is None:
        return fail
    xs, ys, d, bg = data
    weights = np.ones_like(d)

    # The search runs on offsets from the start (du, dv): scipy's steps and tolerances are relative
    # to the parameters, and on absolute pixel coordinates (u ≈ 600) its finite-difference step
    # (1e-3 × 600 = 0.6 px) and stopping rule (steps below ~0.06 px) would swamp a 3 px ball.
    def unpack(Q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """u, v, r, blur_u, blur_v, each (m,), of the m parameter sets Q (m, n)."""
        m = len(Q)
        r = np.maximum(np.full(m, r0) if fix_radius else Q[:, 2], p.min_radius_px)
        kb = 2 if fix_radius else 3
        b0, b1 = (Q[:, kb], Q[:, kb + 1]) if fit_blur else (np.full(m, bu), np.full(m, bv))
        return u0 + Q[:, 0], v0 + Q[:, 1], r, b0, b1

    n_base = (2 if fix_radius else 3) + (2 if fit_blur else 0)

    def solve(Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Residuals (m, P) and shading coefficients of the m parameter sets Q (m, n) at once."""
        u, v, r, b0, b1 = unpack(Q)
        A = _sphere_basis_many(xs, ys, u, v, r, b0, b1, p.time_step_px, p.shading_order, geom, light)
        target = d + A[:, 0] * bg  # I − B(1 − C)
        if shadow:
            # The ball's shadow on the court, which meets the ball at the contact: the background
            # darkened (by an unknown share) over a soft ellipse below the ball, hidden behind it.
            su, sv, sq = Q[:, n_base], Q[:, n_base + 1], Q[:, n_base + 2]
            a_s, b_s = 1.05 * r, np.maximum(sq, 0.1) * r
            rho = np.hypot((xs - u[:, None] - su[:, None]) / a_s[:, None], (ys - v[:, None] - sv[:, None]) / b_s[:, None])
            edge = np.maximum(0.15 * r, 0.7) / b_s  # a penumbra about a pixel wide
            S = np.clip((1.0 - rho) / edge[:, None] + 0.5, 0.0, 1.0)
            A = np.concatenate([A, (-bg * (1.0 - A[:, 0]) * S)[:, None]], axis=1)
        Aw = A * weights
        G = Aw @ A.transpose(0, 2, 1) + 1e-6 * np.eye(A.shape[1])
        coef = np.linalg.solve(G, Aw @ target[:, :, None])[:, :, 0]
        return (target - (coef[:, None, :] @ A)[:, 0]) * np.sqrt(weights), coef

    s = 2 * p.max_shift_px
    q0 = [0.0, 0.0]
    lo, hi = [-s, -s], [s, s]
    if not fix_radius:
        q0.append(max(r0, p.min_radius_px))
        lo.append(p.min_radius_px)
        hi.append(max(3.0 * r0, r0 + 4.0))
    if fit_blur:
        q0 += [bu, bv]
        lo += [-np.inf, -np.inf]
        hi += [np.inf, np.inf]
    if shadow:  # offset of the shadow's centre from the ball's, and its height over width
        rr = max(r0, p.min_radius_px)
        q0 += [0.0, 0.7 * rr, 0.6]
        lo += [-1.5 * rr, 0.0, 0.2]
        hi += [1.5 * rr, 2.0 * rr, 1.2]
    q = np.array(q0, float)
    try:
        for rnd in range(2):  # the reweighted round starts where the first stopped: a few steps do
            problem = BatchedDifferences(lambda Q: solve(Q)[0], lo, hi, rel_step=1e-3)  # with this round's weights
            q = least_squares(problem.fun, q, jac=problem.jac, bounds=(lo, hi), xtol=p.xtol, ftol=p.ftol,
                              max_nfev=p.max_nfev if rnd == 0 else p.reweighted_nfev).x
            # Reweight once: pixels the sphere cannot explain (a limb, a shadow, a code block) count less.
            res = solve(q[None])[0][0]
            sigma = max(1.4826 * float(np.median(np.abs(res))), 0.5)
            weights = 1.0 / np.maximum(1.0, (np.abs(res) / (p.robust_sigma * sigma)) ** 2)
    except (ValueError, np.linalg.LinAlgError):
        return fail
    res_m, coef_m = solve(q[None])
    res, coef = res_m[0], coef_m[0]
    rms = float(np.sqrt(np.mean(res * res)))
    u, v, r, b0, b1 = (float(x[0]) for x in unpack(q[None]))
    # What the ball explains: the squared residual of "no ball here" (I = B) minus the fit's, in
    # units of the noise; a fit that explains little has found nothing to measure.
    explained = float(np.sum(weights * d * d) - np.sum(res * res)) / (sigma * sigma)
    ok = bool(math.hypot(u - u0, v - v0) <= p.max_shift_px and r > p.min_radius_px and explained > p.min_explained)
    return SphereFit(float(u), float(v), float(r), float(b0), float(b1), rms, explained, ok)


def _seconds_from_first(points: Sequence["TrackPoint"]) -> np.ndarray:
    """The points' times in seconds from the first one's, the difference taken in integer ns:
    absolute sensor-clock times (~1e13 ns) in seconds carry float rounding that the fits amplify,
    and the same window then measured differently on another clock origin (the daemon's sensor
    clock against a clip's own times)."""
    if not points:
        return np.zeros(0)
    t0 = points[0].t_ns
    return np.array([q.t_ns - t0 for q in points], float) * 1e-9


def _end_velocity(points: Sequence["TrackPoint"], k: int, chord: np.ndarray) -> tuple[np.ndarray, bool]:
    """The image velocity at a track's first or last point k, and whether the motion changes there.
    The chord to the next point is the velocity half a step inwards: on a curved path (gravity,
    perspective) its direction is off by the turn over that half step, and a blur of 10-20 px
    drawn in that direction pulls the fitted centre across the motion. A parabola through the
    three end points has the right tangent (on noise-free begira renders, true tracks: the end
    points' error across the motion 0.58 -> 0.46 px RMS; most of the rest was their radius)."""
    side = [k, k + 1, k + 2] if k == 0 else [k, k - 1, k - 2]
    if min(side) < 0 or max(side) >= len(points):
        return chord, False
    t = _seconds_from_first([points[j] for j in side])
    if not (np.all(np.diff(t) > 0) or np.all(np.diff(t) < 0)):
        return chord, False
    uv = np.array([[points[j].u, points[j].v] for j in side], float)
    steps = np.diff(uv, axis=0) / np.diff(t)[:, None]  # the two chords' velocities, outwards in
    if float(np.linalg.norm(steps[1] - steps[0])) > SphereFitParams.free_blur_ratio * max(float(np.linalg.norm(steps[0])), 1e-9):
        return chord, True  # a bounce or a deflection next to the end: the fit takes the blur
    # derivative at t[0] of the quadratic through the three points (Lagrange form)
    t0, t1, t2 = t
    w = np.array([(2 * t0 - t1 - t2) / ((t0 - t1) * (t0 - t2)), (t0 - t2) / ((t1 - t0) * (t1 - t2)),
                  (t0 - t1) / ((t2 - t0) * (t2 - t1))])
    return w @ uv, False


def _blur_vectors(points: Sequence["TrackPoint"], exposure_s: Sequence[float]) -> list[tuple[float, float, bool]]:
    """Image travel during each point's exposure from its track neighbours, and whether the motion
    changes there (a bounce, a deflection: then the fit takes the blur as free parameters)."""
    out: list[tuple[float, float, bool]] = []
    n = len(points)
    for k, pt in enumerate(points):
        vel: list[np.ndarray] = []
        for a, b in ((k - 1, k), (k, k + 1)):
            if 0 <= a and b < n and points[b].t_ns > points[a].t_ns:
                dt = (points[b].t_ns - points[a].t_ns) * 1e-9
                vel.append(np.array([points[b].u - points[a].u, points[b].v - points[a].v]) / dt)
        if not vel:
            out.append((0.0, 0.0, True))
            continue
        v = np.mean(vel, axis=0)
        turn = len(vel) == 2 and float(np.linalg.norm(vel[1] - vel[0])) > SphereFitParams.free_blur_ratio * max(
            float(np.linalg.norm(v)), 1e-9)
        if len(vel) == 1:
            v, turn = _end_velocity(points, k, v)
        e = exposure_s[k]
        out.append((float(v[0] * e), float(v[1] * e), turn))
    return out


def _smooth_radius(t_s: np.ndarray, r_px: np.ndarray, ok: np.ndarray, half_window: int = 4) -> np.ndarray:
    """The image radius follows the ball's distance, which changes smoothly: a local robust line
    of 1/r against time (±half_window points) replaces each point's own noisy radius."""
    out = r_px.copy()
    idx = np.flatnonzero(ok)
    if len(idx) < 3:
        return out
    for k in range(len(r_px)):
        near = idx[np.argsort(np.abs(idx - k), kind="stable")[: 2 * half_window + 1]]
        tt, ir = t_s[near] - t_s[k], 1.0 / r_px[near]
        w = np.ones_like(tt)
        for _ in range(3):  # IRLS with Huber weights against a stray radius
            c = np.polyfit(tt, ir, 1, w=w)
            res = ir - np.polyval(c, tt)
            sig = max(1.4826 * float(np.median(np.abs(res))), 1e-4)
            w = np.sqrt(1.0 / np.maximum(1.0, np.abs(res) / (2.0 * sig)))
        out[k] = 1.0 / max(float(c[1]), 1e-3)
    return out


def refine_track(frames: Sequence[np.ndarray], track: "Track", exposure_us: float | Sequence[float], *args: Any,
                 **kwargs: Any) -> "Track":
    """The track with each point's centre and radius from a moving-sphere fit: refinement()'s
    track (the same arguments)."""
    return refinement(frames, track, exposure_us, *args, **kwargs).track


def refinement(
    frames: Sequence[np.ndarray],
    track: "Track",
    exposure_us: float | Sequence[float],
    focal_px: float | None = None,
    principal_px: tuple[float, float] | None = None,
    params: SphereFitParams | None = None,
    half_window: int | None = None,
    around_frame: int | None = None,
    pool: "FitPool | None" = None,
    detector_share: float = 0.0,
    detector_share_no_light: float | None = None,
    up_camera: np.ndarray | None = None,
    radius_px: Mapping[int, float] | None = None,
    blur_px: Mapping[int, tuple[float, float]] | None = None,
) -> "Refinement":
    """The track with each point's centre and radius from a moving-sphere fit (fit_sphere), and
    the work that found them (Refinement: again() refines the track once more with known radii).

    `frames` are the grey frames the track's `frame` indices refer to; `exposure_us` is one value
    or one per frame (the recording index has it per frame). The blur vector of a point is its
    image velocity from the track's neighbours × its exposure. `focal_px` and `principal_px`
    (from the calibration's K) give the off-axis ellipse of the outline; without them it is a
    circle. Two passes: centre and radius per point, then the centre again with the radius
    smoothed along the track (radius and centre trade off when the underside is dark). A point
    whose fit fails or strays keeps the detector's centre (and `refined` False; True where the fit
    took, None outside `half_window`).

    `half_window` (frames) limits the fits to the points within that many frames of
    `around_frame` (default: bounce_frame(track), where the motion breaks): the centres there
    decide the contact, and a point costs ~25 ms (two fits), so a ball seen for the whole 3 s window would
    otherwise take seconds. None refines every point.

    `pool` (fitpool.FitPool) runs the independent per-point fits on several processes; the result
    is the same as without it.

    `detector_share` (0..1): a refined point's centre is this share of the detector's centre plus
    the rest of the fit's. Where the two err independently the blend beats both (measure.py says
    by how much for the shipped detector); 0 keeps the fit's centre alone.
    `detector_share_no_light` is the share instead where the clip's light could not be judged (too
    few balls large enough to show their shading): the fit's centres are worse there (None: the same).

    `up_camera`: the court's vertical in camera axes (the calibration's R[:, 2]); the clip's light
    is then looked for above the court only (estimate_light's `up`).

    `radius_px` (frame → image radius, px): radii known from elsewhere (the flight a first bounce
    fit found, bounce.flight_radii_px) replace the radius smoothed along the track in the second
    pass for those frames; `blur_px` (frame → image travel over the exposure) likewise replaces the
    blur from the track's neighbours, where it is near that (else the flight misses the frame).
    """
    for name, share in (("detector_share", detector_share), ("detector_share_no_light", detector_share_no_light)):
        if share is not None and not 0.0 <= share <= 1.0:
            raise UsageError(f"{name}={share} is outside 0..1", hint="give the detector's share of the centre")
    p = params or SphereFitParams()
    pts = sorted(track.points, key=lambda q: q.t_ns)
    centre = (bounce_frame(track) if around_frame is None else int(around_frame)) if pts else 0
    if half_window is not None and pts:
        inside = [abs(q.frame - centre) <= half_window for q in pts]
    else:
        inside = [True] * len(pts)
    if np.ndim(exposure_us) == 0:
        exp_s = [float(exposure_us) * 1e-6] * len(pts)  # type: ignore[arg-type]
    else:
        per_frame = list(exposure_us)  # type: ignore[arg-type]
        if len(per_frame) != len(frames):
            raise UsageError(f"{len(per_frame)} exposures for {len(frames)} frames",
                             hint="pass one exposure_us per frame, or one for all")
        exp_s = [float(per_frame[q.frame]) * 1e-6 for q in pts]
    blurs = _blur_vectors(pts, exp_s)  # from all points: a window's end still has both neighbours
    if blur_px:
        for k, q in enumerate(pts):
            known = _agreeing_blur(blur_px, q.frame, blurs[k][:2])
            if known is not None:
                blurs[k] = (known[0], known[1], False)
    sel = [k for k, keep in enumerate(inside) if keep]
    geoms = [OutlineGeometry.at(pts[k].u, pts[k].v, focal_px, principal_px) for k in sel]
    run = map if pool is None else pool.map

    low = {k: abs(pts[k].frame - centre) <= p.shadow_frames for k in sel}  # the shadow may meet the ball
    # First pass: centre and free radius on every radius_every-th point and near the bounce (there
    # also with the shadow). The fits are independent: `pool` may run them on other cores.
    todo: list[tuple[int, bool]] = []  # (j, with shadow)
    jobs: list[FitJob] = []
    for j, (k, g) in enumerate(zip(sel, geoms)):
        if not (low[k] or j % p.radius_every == 0 or j == len(sel) - 1):
            continue  # its radius comes from the smoothed neighbours
        q, (bu, bv, free) = pts[k], blurs[k]
        for with_shadow in ((False, True) if low[k] else (False,)):
            todo.append((j, with_shadow))
            jobs.append(FitJob.cut(frames, q.frame, q.u, q.v, max(q.radius_px, 1.0) * p.radius_gain, (bu, bv), p, g,
                                   fit_blur=free, shadow=with_shadow))
    done = dict(zip(todo, run(fit_patch, jobs)))
    first: list[SphereFit | None] = []
    for j, k in enumerate(sel):
        f = done.get((j, False))
        if f is not None and low[k]:
            fs = done[(j, True)]
            low[k] = f.ok and _shadow_earns_its_place(f, fs, p)
            f = fs if low[k] else f
        first.append(f)
    light = None
    if p.light:
        light = estimate_light(frames, [(pts[k].frame, f, g) for k, f, g in zip(sel, first, geoms) if f is not None], p,
                               run=run, up=up_camera)
    ok = np.array([f is not None and f.ok for f in first], bool)
    t_s = _seconds_from_first([pts[k] for k in sel])
    r_first = np.array([f.radius_px if f is not None else np.nan for f in first], float)
    radius = _smooth_radius(t_s, r_first, ok)  # NaN for a point without its own fit when too few fits to smooth
    if radius_px:
        for j, k in enumerate(sel):
            known = radius_px.get(int(pts[k].frame))
            if known is not None and math.isfinite(known) and known >= p.min_radius_px:
                radius[j] = float(known)
    # Second pass: the centre again with the smoothed radius (and the clip's light).
    state = Refinement(track=track, frames=frames, pts=pts, sel=sel, geoms=geoms, blurs=blurs, first=first, low=low,
                       light=light, params=p,
                       share=detector_share if light is not None or detector_share_no_light is None else detector_share_no_light)
    out = list(pts)
    for k in sel:  # tried; those the fits below move become True
        out[k] = dataclasses.replace(pts[k], refined=False)
    todo2 = [(j, k, float(r)) for j, (k, r) in enumerate(zip(sel, radius))]
    refined = state._final_fits(todo2, out, run)
    log_event(log, "refine_track", level=logging.DEBUG, points=len(pts), fitted=len(sel), refined=refined)
    state.track = dataclasses.replace(track, points=out)
    return state


@dataclass
class Refinement:
    """refine_track's work on one track: the refined track, and what its first pass found (the
    free-radius fits, the shadow choices, the clip's light) to refine the track again with radii
    known from elsewhere (again()) without doing that work twice."""

    track: "Track"  # the refined track
    frames: Sequence[np.ndarray]
    pts: list["TrackPoint"]  # the input points in time order
    sel: list[int]  # indices into pts of the points fitted (within half_window)
    geoms: list[OutlineGeometry]  # per sel
    blurs: list[tuple[float, float, bool]]  # per pts: blur vector, and whether the fit frees it
    first: list[SphereFit | None]  # per sel: the free-radius fit (None: not every point has one)
    low: dict[int, bool]  # per pts index in sel: the final fit models the shadow
    light: np.ndarray | None
    params: SphereFitParams
    share: float  # the detector's share of a refined centre

    def _final_fits(self, todo: Sequence[tuple[int, int, float]], out: list["TrackPoint"], run: Callable,
                    blur_px: Mapping[int, tuple[float, float]] | None = None, retry_failed: bool = False,
                    contact_frame: int | None = None) -> int:
        """The fixed-radius fits of (j into sel, k into pts, radius): a fit that takes replaces
        out[k] (the detector's share blended in); returns how many took. `blur_px` replaces a
        point's blur where it agrees with the track's (_agreeing_blur). `retry_failed`: a point
        whose free-radius fit failed is fitted too, from the detection, as one without a
        free-radius fit (the radius given is known, not smoothed from fits). `contact_frame`: the
        shadow is chosen again around it (within shadow_frames) and where the first pass chose it:
        each such point is fitted with and without it, and keeps it where it earns its place."""
        p, frames, light = self.params, self.frames, self.light
        jobs: list[FitJob] = []
        took: list[tuple[int, float, int]] = []  # (k, radius, how many jobs: 2 = without and with the shadow)
        for j, k, r in todo:
            q, f, g = self.pts[k], self.first[j], self.geoms[j]
            bu, bv, free = self.blurs[k]
            known = _agreeing_blur(blur_px, q.frame, (bu, bv))
            if contact_frame is None:
                shadows: tuple[bool, ...] = (f is not None and self.low[k],)
            elif abs(q.frame - contact_frame) <= p.shadow_frames or self.low[k]:
                shadows = (False, True)
            else:
                shadows = (False,)
            if f is None or (retry_failed and not f.ok):  # start from the detection with the radius given
                if not np.isfinite(r):
                    continue
                if known is not None:
                    (bu, bv), free = known, False
                jobs += [FitJob.cut(frames, q.frame, q.u, q.v, float(r), (bu, bv), p, g, fit_blur=free, fix_radius=True,
                                    shadow=sh, light=light) for sh in shadows]
            elif not f.ok:
                continue
            else:
                blur = known if known is not None else (f.blur_u_px, f.blur_v_px)
                jobs += [FitJob.cut(frames, q.frame, f.u, f.v, float(r), blur, p, g, fix_radius=True, shadow=sh, light=light)
                         for sh in shadows]
            took.append((k, float(r), len(shadows)))
        results = iter(run(fit_patch, jobs))
        chosen: list[tuple[int, float, SphereFit, FitJob]] = []  # (k, radius, fit, the job that gave it)
        at = 0
        for k, r, m in took:
            s, job = next(results), jobs[at]
            if m == 2:  # without and with the shadow: the first pass's rule
                fs = next(results)
                if fs.ok and not s.ok or _shadow_earns_its_place(s, fs, p):
                    s, job = fs, jobs[at + 1]
            at += m
            chosen.append((k, r, s, job))
        if contact_frame is not None and p.second_start_px > 0:
            chosen = self._second_starts(chosen, run, contact_frame)
        a, n = self.share, 0
        for k, r, s, _ in chosen:
            q = self.pts[k]
            if s.ok and math.hypot(s.u - q.u, s.v - q.v) <= p.max_shift_px:
                n += 1
                out[k] = dataclasses.replace(q, u=(1.0 - a) * s.u + a * q.u, v=(1.0 - a) * s.v + a * q.v, radius_px=r,
                                             refined=True)
        return n

    def _second_starts(self, chosen: list[tuple[int, float, SphereFit, FitJob]], run: Callable,
                       contact_frame: int) -> list[tuple[int, float, SphereFit, FitJob]]:
        """`chosen` with the fits near `contact_frame` replaced where a start second_start_px along
        the blur (_second_start_signs says which way), on the same pixels, explains them clearly
        better (SphereFitParams says why). The shadow stays as chosen."""
        p = self.params
        rms = [s.rms for _, _, s, _ in chosen if s.ok]
        if not rms:
            return chosen
        ceiling = p.second_start_rms_ratio * float(np.median(rms))
        which: list[int] = []
        jobs: list[FitJob] = []
        for i, (k, _, s, job) in enumerate(chosen):
            length = math.hypot(job.blur_uv[0], job.blur_uv[1])
            if not s.ok or length < 0.5 or abs(self.pts[k].frame - contact_frame) > p.second_start_frames:
                continue
            eu, ev = job.blur_uv[0] / length, job.blur_uv[1] / length
            for sign in self._second_start_signs(eu, ev):
                d = sign * p.second_start_px
                which.append(i)
                jobs.append(dataclasses.replace(job, u0=job.u0 + d * eu, v0=job.v0 + d * ev))
        out = list(chosen)
        best: dict[int, float] = {}
        for i, f in zip(which, run(fit_patch, jobs)):
            k, r, s, job = chosen[i]
            q = self.pts[k]
            if not f.ok or not 0 < f.rms <= ceiling or math.hypot(f.u - q.u, f.v - q.v) > p.max_shift_px:
                continue
            gain = len(job.data[0]) * (s.rms ** 2 / f.rms ** 2 - 1.0) if job.data is not None else 0.0
            if gain > p.second_start_chi2 and gain > best.get(i, 0.0):
                best[i] = gain
                out[i] = (k, r, f, job)
        if best:
            log_event(log, "second_starts", level=logging.DEBUG, tried=len(jobs), taken=len(best))
        return out

    def _second_start_signs(self, eu: float, ev: float) -> tuple[float, ...]:
        """Which way along the blur direction (eu, ev) to start again: the false minimum lies on the
        ball's lit side, so with the clip's light known only the start away from it (on the dev
        seeds every second start that won lay that way), else both."""
        if self.light is None:
            return (1.0, -1.0)
        lx, ly = float(self.light[0]), float(self.light[1])  # camera axes: x, y along the image's u, v
        norm = math.hypot(lx, ly)
        cos = (eu * lx + ev * ly) / norm if norm > 1e-9 else 0.0
        if abs(cos) < 0.2:  # the blur runs across the light: no side to prefer
            return (1.0, -1.0)
        return (-1.0,) if cos > 0 else (1.0,)

    def again(self, radius_px: Mapping[int, float], blur_px: Mapping[int, tuple[float, float]] | None = None,
              pool: "FitPool | None" = None, contact_frame: int | None = None) -> "Track":
        """The track refined again where a frame's image radius is known (frame → px; the flight a
        first bounce fit found, bounce.flight_radii_px), and its blur (frame → travel over the
        exposure, taken where it agrees with the track's): the final fit of those points with that
        radius, from the first pass's fits and light. The shadow is chosen again around
        `contact_frame` (the fitted flight's, where known; the first pass only had the track's
        sharpest turn). Every other point, and one whose fit does not take, keeps what
        refine_track gave it."""
        min_r = self.params.min_radius_px
        todo = [(j, k, float(r)) for j, k in enumerate(self.sel)
                if (r := radius_px.get(int(self.pts[k].frame))) is not None and math.isfinite(r) and r >= min_r]
        out = list(self.track.points)
        n = self._final_fits(todo, out, map if pool is None else pool.map, blur_px, retry_failed=True,
                             contact_frame=contact_frame)
        log_event(log, "refine_again", level=logging.DEBUG, points=len(todo), refined=n)
        return dataclasses.replace(self.track, points=out)


def _shadow_earns_its_place(plain: SphereFit, shadowed: SphereFit, p: SphereFitParams) -> bool:
    """Whether the fit with the shadow is kept over the one without: its 3 parameters must earn
    their place (or a shaded underside, a textured court pass for one), a clear share of the
    residual (p.shadow_gain), not a sliver of a large sum."""
    return shadowed.ok and shadowed.rms ** 2 < (1.0 - p.shadow_gain) * plain.rms ** 2


def _agreeing_blur(blur_px: Mapping[int, tuple[float, float]] | None, frame: int,
                   track_blur: tuple[float, float]) -> tuple[float, float] | None:
    """The known blur of `frame` where it lies near the track's own (within half its length + 2 px:
    else the flight misses that frame), else None."""
    known = None if not blur_px else blur_px.get(int(frame))
    if known is None or not all(math.isfinite(x) for x in known):
        return None
    bu, bv = track_blur
    if math.hypot(known[0] - bu, known[1] - bv) > 0.5 * math.hypot(bu, bv) + 2.0:
        return None
    return float(known[0]), float(known[1])


def bounce_frame(track: "Track") -> int:
    """The frame where the track's motion breaks: the tracker's last velocity restart if it forked
    there (Track.jump_frames), else the largest change of the image velocity between consecutive
    steps (a bounce, a deflection); the middle point for a track too short to tell."""
    pts = sorted(track.points, key=lambda q: q.t_ns)
    jumps = [f for f in getattr(track, "jump_frames", []) or [] if pts and pts[0].frame < f < pts[-1].frame]
    if jumps:
        return int(jumps[-1])
    if len(pts) < 3:
        return int(pts[len(pts) // 2].frame) if pts else 0
    t = _seconds_from_first(pts)
    uv = np.array([[q.u, q.v] for q in pts], float)
    vel = np.diff(uv, axis=0) / np.diff(t)[:, None]
    change = np.linalg.norm(np.diff(vel, axis=0), axis=1)  # at points 1..n-2
    return int(pts[1 + int(np.argmax(change))].frame)
