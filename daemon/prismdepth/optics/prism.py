"""Ray optics of a camera behind a right-angle bi-prism: pure maths, no I/O.

Coordinates follow OpenCV's camera frame: the origin is the camera's optical
centre (the pinhole), X to the right, Y downward, Z forward along the optical
axis, all in millimetres. Pixels are ``(u, v)`` = (column, row) with pixel
centres at integers.

The prism is a right-angle (45-90-45) prism whose hypotenuse face -- the
*base* -- faces the lens, with its 90 degree apex edge pointing at the scene
and running vertically (along Y) through the optical axis. Each half of the
prism is then a wedge of angle ``alpha`` (the paper's prism angle, 45 degrees):
a ray from the right half of the sensor enters the base, leaves through the
right leg face and is bent towards the apex, so it sees the *left* side of the
scene, and vice versa. Rays close to the optical axis meet the leg faces beyond
the critical angle and are totally internally reflected back towards the
camera: the dark band between the two half-images.

References: Dissanayaka et al., "Calibration of Bi-prism Stereo Systems: A
Model Free Approach", section 3.1, Eqs. (1) and (2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "SELLMEIER",
    "refractive_index",
    "critical_angle_deg",
    "prism_angles_2d",
    "refract",
    "reflect",
    "fresnel_transmittance",
    "PinholeCamera",
    "PrismPose",
    "Prism",
    "Trace",
    "RAY_OK",
    "RAY_BLOCKED",
    "RAY_TIR",
    "RAY_END_FACE",
    "trace_fast",
]

# Sellmeier coefficients (B1, B2, B3, C1, C2, C3), C in square micrometres.
# N-BK7 from the SCHOTT datasheet; n_d(587.56 nm) = 1.5168.
SELLMEIER: dict[str, tuple[float, float, float, float, float, float]] = {
    "N-BK7": (1.03961212, 0.231792344, 1.01046945, 0.00600069867, 0.0200179144, 103.560653),
    # Fused silica (Malitson 1965), for rigs built with a UV-grade prism.
    "fused-silica": (0.6961663, 0.4079426, 0.8974794, 0.0684043**2, 0.1162414**2, 9.896161**2),
}

# Status of a traced ray (see Prism.trace).
RAY_OK = 0  #: left the prism through a leg face: it sees the scene
RAY_BLOCKED = 1  #: missed the prism's base face: it sees the black mount
RAY_TIR = 2  #: totally internally reflected until it went back to the camera
RAY_END_FACE = 3  #: left through a ground end face of the prism: dark


def refractive_index(wavelength_nm: ArrayLike, material: str = "N-BK7") -> NDArray[np.float64]:
    """Refractive index of a glass by the Sellmeier equation.

    .. math:: n^2(\\lambda) = 1 + \\sum_{k=1}^{3} \\frac{B_k \\lambda^2}{\\lambda^2 - C_k}

    Parameters
    ----------
    wavelength_nm : array_like
        Vacuum wavelength in nanometres.
    material : str
        A key of :data:`SELLMEIER`.

    Returns
    -------
    ndarray of float64, same shape as ``wavelength_nm``
    """
    try:
        b1, b2, b3, c1, c2, c3 = SELLMEIER[material]
    except KeyError:
        raise ValueError(
            f"unknown prism material {material!r}; expected one of {sorted(SELLMEIER)}"
        ) from None
    lam2 = (np.asarray(wavelength_nm, dtype=np.float64) / 1000.0) ** 2
    return np.sqrt(1.0 + b1 * lam2 / (lam2 - c1) + b2 * lam2 / (lam2 - c2) + b3 * lam2 / (lam2 - c3))


def critical_angle_deg(n_glass: float, n_outside: float = 1.0) -> float:
    """Critical angle for total internal reflection, ``asin(n_outside / n_glass)``, in degrees."""
    return math.degrees(math.asin(n_outside / n_glass))


class PrismAngles2D(NamedTuple):
    """Angles (radians) of a ray crossing a thin prism in its principal section."""

    theta_r1: NDArray[np.float64]  #: refraction angle at the entry face
    theta_i2: NDArray[np.float64]  #: incidence angle at the exit face, Eq. (1)
    theta_r2: NDArray[np.float64]  #: refraction angle at the exit face (NaN where TIR)
    deviation: NDArray[np.float64]  #: total deviation, Eq. (2) (NaN where TIR)


def prism_angles_2d(theta_i1_rad: ArrayLike, alpha_rad: float, n: float) -> PrismAngles2D:
    """The paper's Eqs. (1) and (2) for a ray in the principal section of a prism.

    .. math::

        \\sin\\theta_{i1} = n \\sin\\theta_{r1}, \\qquad
        \\alpha = \\theta_{r1} + \\theta_{i2} \\quad (1), \\qquad
        n \\sin\\theta_{i2} = \\sin\\theta_{r2}, \\qquad
        \\delta = \\theta_{i1} + \\theta_{r2} - \\alpha \\quad (2)

    Angles are measured from each face's normal, positive towards the prism's
    apex side as in the paper's Figure 4(a).

    Parameters
    ----------
    theta_i1_rad : array_like
        Incidence angle at the entry face, radians.
    alpha_rad : float
        Prism angle between entry and exit faces, radians.
    n : float
        Refractive index of the glass (outside is air, n = 1).
    """
    theta_i1 = np.asarray(theta_i1_rad, dtype=np.float64)
    theta_r1 = np.arcsin(np.sin(theta_i1) / n)
    theta_i2 = alpha_rad - theta_r1
    s = n * np.sin(theta_i2)
    with np.errstate(invalid="ignore"):
        theta_r2 = np.where(np.abs(s) <= 1.0, np.arcsin(np.clip(s, -1.0, 1.0)), np.nan)
    return PrismAngles2D(theta_r1, theta_i2, theta_r2, theta_i1 + theta_r2 - alpha_rad)


def refract(
    d: NDArray[np.float64], normal: NDArray[np.float64], eta: ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Vector form of Snell's law.

    Parameters
    ----------
    d : ndarray, shape (N, 3)
        Unit directions of the incident rays.
    normal : ndarray, shape (N, 3) or (3,)
        Unit surface normals pointing back towards the incident side
        (``dot(d, normal) < 0``).
    eta : array_like, shape (N,) or scalar
        Ratio ``n_incident / n_transmitted``.

    Returns
    -------
    t : ndarray, shape (N, 3)
        Unit refracted directions (the reflected direction where TIR).
    tir : ndarray of bool, shape (N,)
        True where the ray is totally internally reflected.
    """
    normal = np.broadcast_to(normal, d.shape)
    eta = np.broadcast_to(np.asarray(eta, dtype=np.float64), (d.shape[0],))
    cos_i = -np.einsum("ij,ij->i", d, normal)
    sin2_t = eta**2 * (1.0 - cos_i**2)
    tir = sin2_t > 1.0
    cos_t = np.sqrt(np.clip(1.0 - sin2_t, 0.0, None))
    t = eta[:, None] * d + (eta * cos_i - cos_t)[:, None] * normal
    if np.any(tir):
        t[tir] = reflect(d[tir], normal[tir])
    return t, tir


def reflect(d: NDArray[np.float64], normal: NDArray[np.float64]) -> NDArray[np.float64]:
    """Mirror ``d`` (N, 3) about the plane of unit ``normal`` (N, 3) or (3,)."""
    return d - 2.0 * np.einsum("ij,ij->i", d, np.broadcast_to(normal, d.shape))[:, None] * normal


def fresnel_transmittance(cos_i: ArrayLike, n1: ArrayLike, n2: ArrayLike) -> NDArray[np.float64]:
    """Power transmittance of unpolarised light through one interface (0 where TIR).

    The mean of the s and p Fresnel transmittances, ``T = 1 - (R_s + R_p) / 2``.
    """
    cos_i = np.abs(np.asarray(cos_i, dtype=np.float64))
    n1 = np.asarray(n1, dtype=np.float64)
    n2 = np.asarray(n2, dtype=np.float64)
    sin2_t = (n1 / n2) ** 2 * (1.0 - cos_i**2)
    cos_t = np.sqrt(np.clip(1.0 - sin2_t, 0.0, None))
    with np.errstate(invalid="ignore", divide="ignore"):
        r_s = ((n1 * cos_i - n2 * cos_t) / (n1 * cos_i + n2 * cos_t)) ** 2
        r_p = ((n1 * cos_t - n2 * cos_i) / (n1 * cos_t + n2 * cos_i)) ** 2
    t = 1.0 - 0.5 * (r_s + r_p)
    return np.where(sin2_t >= 1.0, 0.0, np.nan_to_num(t, nan=0.0))


@dataclass(frozen=True)
class PinholeCamera:
    """A pinhole camera with radial (Brown-Conrady k1, k2, k3) lens distortion.

    Distortion maps undistorted normalised coordinates ``(x, y)`` to distorted
    ones, ``(x, y) * (1 + k1 r^2 + k2 r^4 + k3 r^6)``, as OpenCV does.
    """

    width: int
    height: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    k1: float = 0.0
    k2: float = 0.0
    k3: float = 0.0

    def _radial(self, r2: NDArray[np.float64]) -> NDArray[np.float64]:
        return 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3))

    def pixel_to_ray(self, u_px: ArrayLike, v_px: ArrayLike) -> NDArray[np.float64]:
        """Unit ray directions (N, 3) leaving the optical centre through pixels ``(u, v)``.

        Undistorts by fixed-point iteration, which converges for the mild
        distortion of small camera modules (|k1| well below 1).
        """
        u = np.asarray(u_px, dtype=np.float64).ravel()
        v = np.asarray(v_px, dtype=np.float64).ravel()
        xd = (u - self.cx_px) / self.fx_px
        yd = (v - self.cy_px) / self.fy_px
        x, y = xd.copy(), yd.copy()
        if self.k1 or self.k2 or self.k3:
            for _ in range(30):
                f = self._radial(x * x + y * y)
                x_new, y_new = xd / f, yd / f
                # 1e-12 in normalised units is ~1e-9 px: far below anything measured.
                done = max(float(np.max(np.abs(x_new - x), initial=0.0)),
                           float(np.max(np.abs(y_new - y), initial=0.0))) < 1e-12
                x, y = x_new, y_new
                if done:
                    break
        d = np.stack([x, y, np.ones_like(x)], axis=1)
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    def ray_to_pixel(self, d: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Pixel coordinates ``(u, v)`` of ray directions ``d`` (N, 3) with ``d_z > 0``."""
        x = d[:, 0] / d[:, 2]
        y = d[:, 1] / d[:, 2]
        f = self._radial(x * x + y * y)
        return self.fx_px * x * f + self.cx_px, self.fy_px * y * f + self.cy_px


def _rotation(roll_deg: float, yaw_deg: float, pitch_deg: float) -> NDArray[np.float64]:
    """Rotation prism-local -> camera: roll about Z, then yaw about Y, then pitch about X."""
    r, y, p = (math.radians(a) for a in (roll_deg, yaw_deg, pitch_deg))
    rz = np.array([[math.cos(r), -math.sin(r), 0], [math.sin(r), math.cos(r), 0], [0, 0, 1]])
    ry = np.array([[math.cos(y), 0, math.sin(y)], [0, 1, 0], [-math.sin(y), 0, math.cos(y)]])
    rx = np.array([[1, 0, 0], [0, math.cos(p), -math.sin(p)], [0, math.sin(p), math.cos(p)]])
    return rz @ ry @ rx


@dataclass(frozen=True)
class PrismPose:
    """Where the prism sits in front of the lens.

    Attributes
    ----------
    gap_mm : float
        Distance along Z from the optical centre to the centre of the base face.
    apex_offset_mm : float
        X offset of the apex edge from the optical axis.
    roll_deg, yaw_deg, pitch_deg : float
        Rotations of the prism about the camera's Z (apex no longer vertical),
        Y (base face turned left/right) and X axes, about the base centre.
    """

    gap_mm: float = 3.0
    apex_offset_mm: float = 0.0
    roll_deg: float = 0.0
    yaw_deg: float = 0.0
    pitch_deg: float = 0.0


class Trace(NamedTuple):
    """Rays after the prism, in the camera frame; all arrays have N rows."""

    origin_mm: NDArray[np.float64]  #: (N, 3) where the ray leaves the glass
    direction: NDArray[np.float64]  #: (N, 3) unit direction after the prism
    throughput: NDArray[np.float64]  #: (N,) Fresnel power transmittance of both faces
    status: NDArray[np.int8]  #: (N,) RAY_OK, RAY_BLOCKED, RAY_TIR or RAY_END_FACE
    face: NDArray[np.int8]  #: (N,) +1 right leg, -1 left leg, 0 no exit to the scene


@dataclass(frozen=True)
class Prism:
    """A right-angle prism of a dispersive glass in a given pose.

    Attributes
    ----------
    angle_deg : float
        Angle between the base and each leg face (the paper's alpha, 45).
    leg_mm : float
        Length of each leg face in the prism's principal section.
    length_mm : float
        Extent of the prism along its apex edge (Y).
    material : str
        A key of :data:`SELLMEIER`.
    pose : PrismPose
    """

    angle_deg: float = 45.0
    leg_mm: float = 15.0
    length_mm: float = 15.0
    material: str = "N-BK7"
    pose: PrismPose = field(default_factory=PrismPose)

    @property
    def base_mm(self) -> float:
        """Width of the base (hypotenuse) face."""
        return 2.0 * self.leg_mm * math.cos(math.radians(self.angle_deg))

    @property
    def height_mm(self) -> float:
        """Distance from the base face to the apex edge."""
        return self.leg_mm * math.sin(math.radians(self.angle_deg))

    def index(self, wavelength_nm: ArrayLike) -> NDArray[np.float64]:
        """Refractive index of the prism's glass at ``wavelength_nm``."""
        return refractive_index(wavelength_nm, self.material)

    def _planes_local(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Outward unit normals (5, 3) and offsets (5,) of the faces, ``n . p <= c`` inside.

        Order: base, right leg, left leg, end face -Y, end face +Y.
        """
        a = math.radians(self.angle_deg)
        half_base = 0.5 * self.base_mm
        sa, ca = math.sin(a), math.cos(a)
        normals = np.array(
            [[0, 0, -1], [sa, 0, ca], [-sa, 0, ca], [0, -1, 0], [0, 1, 0]], dtype=np.float64
        )
        # The legs pass through (+-half_base, *, 0).
        offsets = np.array([0.0, sa * half_base, sa * half_base, 0.5 * self.length_mm, 0.5 * self.length_mm])
        return normals, offsets

    def trace(self, origin_mm: NDArray[np.float64], direction: NDArray[np.float64],
              wavelength_nm: ArrayLike, max_bounces: int = 4) -> Trace:
        """Trace rays from the camera through the prism.

        Parameters
        ----------
        origin_mm : ndarray, shape (N, 3) or (3,)
            Ray origins in the camera frame (usually the optical centre).
        direction : ndarray, shape (N, 3)
            Unit ray directions leaving the camera.
        wavelength_nm : array_like, shape (N,) or scalar
            Wavelength of each ray.
        max_bounces : int
            Internal reflections followed before a ray is declared lost (TIR).

        Returns
        -------
        Trace
        """
        direction = np.asarray(direction, dtype=np.float64)
        n_rays = direction.shape[0]
        rot = _rotation(self.pose.roll_deg, self.pose.yaw_deg, self.pose.pitch_deg)
        offset = np.array([self.pose.apex_offset_mm, 0.0, self.pose.gap_mm])
        o = (np.broadcast_to(np.asarray(origin_mm, dtype=np.float64), direction.shape) - offset) @ rot
        d = direction @ rot
        n_glass = np.broadcast_to(self.index(wavelength_nm), (n_rays,)).astype(np.float64)

        out_o = np.full((n_rays, 3), np.nan)
        out_d = np.full((n_rays, 3), np.nan)
        throughput = np.zeros(n_rays)
        status = np.full(n_rays, RAY_BLOCKED, dtype=np.int8)
        face = np.zeros(n_rays, dtype=np.int8)

        # Entry through the base face z' = 0.
        with np.errstate(divide="ignore", invalid="ignore"):
            s = -o[:, 2] / d[:, 2]
        hit = o + s[:, None] * d
        inside = (
            (d[:, 2] > 0) & (s >= 0)
            & (np.abs(hit[:, 0]) <= 0.5 * self.base_mm)
            & (np.abs(hit[:, 1]) <= 0.5 * self.length_mm)
        )
        idx = np.flatnonzero(inside)
        base_normal = np.array([0.0, 0.0, -1.0])
        cos_i = -d[idx] @ base_normal
        t_in = fresnel_transmittance(cos_i, 1.0, n_glass[idx])
        d_in, _ = refract(d[idx], base_normal, 1.0 / n_glass[idx])
        p = hit[idx]
        weight = t_in
        normals, offsets = self._planes_local()
        status[idx] = RAY_TIR  # until it gets out

        for _ in range(max_bounces + 1):
            if idx.size == 0:
                break
            nd = d_in @ normals.T  # (M, 5)
            npos = p @ normals.T
            with np.errstate(divide="ignore", invalid="ignore"):
                dist = np.where(nd > 1e-12, (offsets - npos) / nd, np.inf)
            which = np.argmin(dist, axis=1)
            step = dist[np.arange(idx.size), which]
            p = p + step[:, None] * d_in
            fn = normals[which]
            n_i = n_glass[idx]
            cos_i = np.einsum("ij,ij->i", d_in, fn)
            d_out, tir = refract(d_in, -fn, n_i)
            leg = (which == 1) | (which == 2)
            leaves = leg & ~tir
            # Out through a leg face: the ray sees the scene.
            sel = idx[leaves]
            out_o[sel] = p[leaves]
            out_d[sel] = d_out[leaves]
            throughput[sel] = weight[leaves] * fresnel_transmittance(cos_i[leaves], n_i[leaves], 1.0)
            status[sel] = RAY_OK
            face[sel] = np.where(which[leaves] == 1, 1, -1)
            # Out through the ground end faces (or back out of the base towards
            # the camera): nothing from the scene arrives along this ray.
            # The end faces are ground, not polished: light that reaches them
            # scatters away (no TIR there), so nothing of the scene arrives.
            end = which >= 3
            status[idx[end]] = RAY_END_FACE
            status[idx[(which == 0) & ~tir]] = RAY_TIR
            keep = tir & ~end
            idx, p, d_in, weight = idx[keep], p[keep], d_out[keep], weight[keep]

        ok = status == RAY_OK
        out_o[ok] = out_o[ok] @ rot.T + offset
        out_d[ok] = out_d[ok] @ rot.T
        return Trace(out_o, out_d, throughput, status, face)


# ---------------------------------------------------------------------------
# The same trace as Prism.trace, one ray at a time in numba: the renderer
# traces tens of millions of rays per frame and the vectorised numpy version
# spends most of its time on temporaries. Prism.trace stays the readable
# reference; tests/test_optics.py checks the two agree. Serial and nogil: the
# renderer runs one call per row chunk on a thread pool (numba's default
# workqueue threading layer must not be entered from several threads at once).

import numba as _nb  # noqa: E402


@_nb.njit(cache=True, nogil=True, inline="always")
def _fresnel_t_scalar(cos_i: float, n1: float, n2: float) -> float:
    cos_i = abs(cos_i)
    sin2_t = (n1 / n2) ** 2 * (1.0 - cos_i * cos_i)
    if sin2_t >= 1.0:
        return 0.0
    cos_t = math.sqrt(1.0 - sin2_t)
    r_s = ((n1 * cos_i - n2 * cos_t) / (n1 * cos_i + n2 * cos_t)) ** 2
    r_p = ((n1 * cos_t - n2 * cos_i) / (n1 * cos_t + n2 * cos_i)) ** 2
    return 1.0 - 0.5 * (r_s + r_p)


@_nb.njit(
    "void(f8[:, ::1], f8[::1], f8[:, ::1], f8[::1], f8[:, ::1], f8[::1], f8, f8, i8,"
    " f8[:, ::1], f8[:, ::1], f8[::1], i1[::1], i1[::1])",
    cache=True, nogil=True,
)
def _trace_kernel(direction, n_glass, normals, offsets, rot, shift, half_base, half_len, max_bounces,
                  out_o, out_d, out_t, out_status, out_face):  # pragma: no cover - compiled
    n_rays = direction.shape[0]
    for i in range(n_rays):
        out_status[i] = RAY_BLOCKED
        out_face[i] = 0
        out_t[i] = 0.0
        for c in range(3):
            out_o[i, c] = np.nan
            out_d[i, c] = np.nan
        # To the prism frame: p_local = R^T (p - shift); the ray starts at the optical centre.
        o0 = -(shift[0] * rot[0, 0] + shift[1] * rot[1, 0] + shift[2] * rot[2, 0])
        o1 = -(shift[0] * rot[0, 1] + shift[1] * rot[1, 1] + shift[2] * rot[2, 1])
        o2 = -(shift[0] * rot[0, 2] + shift[1] * rot[1, 2] + shift[2] * rot[2, 2])
        dx, dy, dz = direction[i, 0], direction[i, 1], direction[i, 2]
        d0 = dx * rot[0, 0] + dy * rot[1, 0] + dz * rot[2, 0]
        d1 = dx * rot[0, 1] + dy * rot[1, 1] + dz * rot[2, 1]
        d2 = dx * rot[0, 2] + dy * rot[1, 2] + dz * rot[2, 2]
        if d2 <= 0.0:
            continue
        s = -o2 / d2
        if s < 0.0:
            continue
        p0, p1, p2 = o0 + s * d0, o1 + s * d1, 0.0
        if abs(p0) > half_base or abs(p1) > half_len:
            continue
        n = n_glass[i]
        # Enter through the base, normal (0, 0, -1): cos_i = d2.
        weight = _fresnel_t_scalar(d2, 1.0, n)
        eta = 1.0 / n
        k = 1.0 - eta * eta * (1.0 - d2 * d2)
        ct = math.sqrt(k)
        # t = eta d + (eta cos_i - cos_t) * normal, normal = (0, 0, -1)
        d0, d1, d2 = eta * d0, eta * d1, eta * d2 - (eta * d2 - ct)
        out_status[i] = RAY_TIR  # until it leaves
        for _bounce in range(max_bounces + 1):
            best = np.inf
            which = -1
            for f in range(5):
                nd = normals[f, 0] * d0 + normals[f, 1] * d1 + normals[f, 2] * d2
                if nd > 1e-12:
                    dist = (offsets[f] - (normals[f, 0] * p0 + normals[f, 1] * p1 + normals[f, 2] * p2)) / nd
                    if dist < best:
                        best = dist
                        which = f
            p0, p1, p2 = p0 + best * d0, p1 + best * d1, p2 + best * d2
            f0, f1, f2 = normals[which, 0], normals[which, 1], normals[which, 2]
            cos_i = f0 * d0 + f1 * d1 + f2 * d2  # > 0: leaving through this face
            sin2_t = n * n * (1.0 - cos_i * cos_i)
            if which >= 3:
                out_status[i] = RAY_END_FACE  # a ground face: the light scatters away
                break
            if sin2_t > 1.0:
                # Total internal reflection: mirror and go on.
                d0, d1, d2 = d0 - 2.0 * cos_i * f0, d1 - 2.0 * cos_i * f1, d2 - 2.0 * cos_i * f2
                continue
            if which == 1 or which == 2:
                ct = math.sqrt(1.0 - sin2_t)
                # Snell with the normal pointing back inside (-f): t = n d + (n cos_i - cos_t) f
                e0 = n * d0 + (ct - n * cos_i) * f0
                e1 = n * d1 + (ct - n * cos_i) * f1
                e2 = n * d2 + (ct - n * cos_i) * f2
                for c in range(3):
                    out_o[i, c] = rot[c, 0] * p0 + rot[c, 1] * p1 + rot[c, 2] * p2 + shift[c]
                    out_d[i, c] = rot[c, 0] * e0 + rot[c, 1] * e1 + rot[c, 2] * e2
                out_t[i] = weight * _fresnel_t_scalar(cos_i, n, 1.0)
                out_status[i] = RAY_OK
                out_face[i] = 1 if which == 1 else -1
            # which == 0: back out through the base towards the camera: stays RAY_TIR
            break


def trace_fast(prism: Prism, direction: NDArray[np.float64], wavelength_nm: ArrayLike,
               max_bounces: int = 4) -> Trace:
    """:meth:`Prism.trace` for rays from the optical centre, compiled (same results).

    Parameters
    ----------
    prism : Prism
    direction : ndarray, shape (N, 3), float64
        Unit ray directions leaving the optical centre.
    wavelength_nm : array_like, shape (N,) or scalar
    """
    direction = np.ascontiguousarray(direction, dtype=np.float64)
    n_rays = direction.shape[0]
    rot = np.ascontiguousarray(_rotation(prism.pose.roll_deg, prism.pose.yaw_deg, prism.pose.pitch_deg))
    shift = np.array([prism.pose.apex_offset_mm, 0.0, prism.pose.gap_mm])
    n_glass = np.array(np.broadcast_to(prism.index(wavelength_nm), (n_rays,)), dtype=np.float64)  # writable copy
    normals, offsets = prism._planes_local()
    out_o = np.empty((n_rays, 3))
    out_d = np.empty((n_rays, 3))
    out_t = np.empty(n_rays)
    status = np.empty(n_rays, dtype=np.int8)
    face = np.empty(n_rays, dtype=np.int8)
    _trace_kernel(direction, n_glass, np.ascontiguousarray(normals), offsets, rot, shift,
                  0.5 * prism.base_mm, 0.5 * prism.length_mm, max_bounces, out_o, out_d, out_t, status, face)
    return Trace(out_o, out_d, out_t, status, face)
