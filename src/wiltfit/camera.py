"""Cameras: how a point of the world (cm, +Z up) lands on a photo's pixel ``(u, v)``.

Two orthographic views with a scale in px/cm, anchored at the pixel of the world origin (the leaf
base), and a pinhole camera (intrinsics ``K`` and pose ``R, t``, e.g. from an ArUco marker).

- **side** view: looks along +Y; image right is +X, image up is +Z.
- **top** view (and a flat scan): looks along -Z; image right is +X, image up is +Y.

Pixels are ``(u, v) = (column, row)`` with ``v`` growing downward, so "image up" is ``-v``.

The leaf's placement in a photo is a rigid rotation of the leaf frame (base at the origin,
midvein +X, +Z up) into the world, :func:`leaf_rotation`; gravity seen from the leaf is
:func:`gravity_in_leaf`, which is what ``down=`` of :func:`wiltfit.pose` takes. Projections are
pure JAX (``jit``, ``vmap``, ``grad``); fitting a camera to image points uses OpenCV, outside.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._errors import WiltfitError
from .images import check_positive, finite_vector

__all__ = [
    "OrthographicCamera",
    "PinholeCamera",
    "project",
    "side_camera",
    "top_camera",
    "leaf_rotation",
    "gravity_in_leaf",
]

VIEWS = ("side", "top")


def _check_points(points) -> Array:
    p = jnp.asarray(points)
    if p.ndim != 2:
        raise WiltfitError(f"points must have shape (k, 3); got ndim {p.ndim}")
    if p.shape[1] != 3:
        raise WiltfitError(f"points must have shape (k, 3); got {p.shape}")
    if not jnp.issubdtype(p.dtype, jnp.floating):
        p = p.astype(float)
    return p


class OrthographicCamera(eqx.Module):
    """An orthographic side or top view with a scale and an anchor pixel.

    A world point ``x`` (cm) maps to

    - side: ``u = anchor_u + s x_X``, ``v = anchor_v - s x_Z`` (looking along +Y),
    - top:  ``u = anchor_u + s x_X``, ``v = anchor_v - s x_Y`` (looking along -Z),

    with ``s = px_per_cm``. The anchor is the pixel of the world origin, i.e. of the leaf base.

    Attributes
    ----------
    view : {"side", "top"}
        Which axis the camera looks along (static).
    px_per_cm : () float
        Image scale, px/cm.
    anchor : (2,) float
        Pixel ``(u, v)`` of the world origin (the leaf base).
    """

    px_per_cm: Float[Array, ""]
    anchor: Float[Array, "2"]
    view: str = eqx.field(static=True, default="side")

    def __check_init__(self):
        if self.view not in VIEWS:
            raise WiltfitError(f"view must be one of {VIEWS}; got {self.view!r}")

    @property
    def depth_axis(self) -> Float[Array, "3"]:
        """Unit vector the camera looks along (world)."""
        return jnp.array([0.0, 1.0, 0.0]) if self.view == "side" else jnp.array([0.0, 0.0, -1.0])

    def project(self, points: Float[ArrayLike, "k 3"]) -> Float[Array, "k 2"]:
        """Pixels ``(u, v)`` of world points (cm). Pure JAX."""
        p = _check_points(points)
        up = p[:, 2] if self.view == "side" else p[:, 1]
        s = jnp.asarray(self.px_per_cm, dtype=p.dtype)
        a = jnp.asarray(self.anchor, dtype=p.dtype)
        return jnp.stack([a[0] + s * p[:, 0], a[1] - s * up], axis=1)

    def unproject(self, pixels: Float[ArrayLike, "k 2"]) -> Float[Array, "k 3"]:
        """World points (cm) on the plane through the origin facing the camera (depth 0)."""
        q = jnp.asarray(pixels, dtype=float)
        if q.ndim != 2 or q.shape[1] != 2:
            raise WiltfitError(f"pixels must have shape (k, 2); got {q.shape}")
        s = jnp.asarray(self.px_per_cm, dtype=q.dtype)
        x = (q[:, 0] - self.anchor[0]) / s
        up = (self.anchor[1] - q[:, 1]) / s
        z = jnp.zeros_like(x)
        if self.view == "side":
            return jnp.stack([x, z, up], axis=1)
        return jnp.stack([x, up, z], axis=1)


def side_camera(px_per_cm: float, anchor: Float[ArrayLike, "2"]) -> OrthographicCamera:
    """Orthographic side view (looks along +Y; image right +X, image up +Z).

    Parameters
    ----------
    px_per_cm : float
        Scale, px/cm, > 0.
    anchor : (2,) float
        Pixel ``(u, v)`` of the leaf base.
    """
    return _ortho("side", px_per_cm, anchor)


def top_camera(px_per_cm: float, anchor: Float[ArrayLike, "2"]) -> OrthographicCamera:
    """Orthographic top view (looks along -Z; image right +X, image up +Y).

    Parameters
    ----------
    px_per_cm : float
        Scale, px/cm, > 0.
    anchor : (2,) float
        Pixel ``(u, v)`` of the leaf base.
    """
    return _ortho("top", px_per_cm, anchor)


def _ortho(view, px_per_cm, anchor) -> OrthographicCamera:
    s = check_positive(px_per_cm, "px_per_cm")
    a = finite_vector(anchor, "anchor", 2, "a pixel (u, v)")
    return OrthographicCamera(jnp.asarray(s), jnp.asarray(a), view=view)


class PinholeCamera(eqx.Module):
    """A pinhole camera in OpenCV's convention.

    ``x_cam = R x_world + t`` (camera frame: x right, y down, z forward, cm);
    ``(u, v) = (fx x/z + cx, fy y/z + cy)`` with ``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``
    (a skew ``K[0, 1]`` is honoured). Lens distortion is not modelled: undistort photos first.

    Attributes
    ----------
    K : (3, 3) float
        Intrinsics, px.
    R : (3, 3) float
        World-to-camera rotation.
    t : (3,) float
        World-to-camera translation, cm.
    """

    K: Float[Array, "3 3"]
    R: Float[Array, "3 3"]
    t: Float[Array, "3"]

    def project(self, points: Float[ArrayLike, "k 3"]) -> Float[Array, "k 2"]:
        """Pixels ``(u, v)`` of world points (cm). Points behind the camera are clamped to a
        depth of 1e-6 cm so that nothing divides by zero. Pure JAX."""
        p = _check_points(points)
        c = p @ self.R.T.astype(p.dtype) + self.t.astype(p.dtype)
        z = jnp.maximum(c[:, 2], 1e-6)
        h = c @ self.K.T.astype(p.dtype)
        return jnp.stack([h[:, 0] / z, h[:, 1] / z], axis=1)

    @property
    def center(self) -> Float[Array, "3"]:
        """Camera centre in the world, cm."""
        return -self.R.T @ self.t

    @classmethod
    def from_matrices(cls, K, R, t) -> "PinholeCamera":
        """Build from NumPy arrays, checking shapes; ``R`` may be a Rodrigues vector (3,)."""
        K = np.asarray(K, dtype=float)
        if K.ndim != 2 or K.shape != (3, 3):
            raise WiltfitError(f"K must have shape (3, 3); got {K.shape}")
        R = np.asarray(R, dtype=float)
        if R.shape == (3,) or R.shape == (3, 1):
            import cv2

            R = cv2.Rodrigues(R.reshape(3, 1))[0]
        if R.ndim != 2 or R.shape != (3, 3):
            raise WiltfitError(f"R must have shape (3, 3) or be a Rodrigues vector (3,); got {R.shape}")
        if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise WiltfitError("R must be a rotation matrix (orthonormal, det +1)")
        t = finite_vector(np.ravel(t), "t", 3, "a translation (3,)")
        return cls(jnp.asarray(K), jnp.asarray(R), jnp.asarray(t))

    @classmethod
    def from_correspondences(
        cls,
        object_points: Float[ArrayLike, "k 3"],
        image_points: Float[ArrayLike, "k 2"],
        K: Float[ArrayLike, "3 3"],
    ) -> "PinholeCamera":
        """Camera pose from ≥ 4 known world points (cm) and their pixels (OpenCV ``solvePnP``).

        For an ArUco marker of side ``a`` cm lying flat at the world origin, pass its corners
        ``[(-a/2, a/2, 0), (a/2, a/2, 0), (a/2, -a/2, 0), (-a/2, -a/2, 0)]`` in the marker's
        corner order (top-left, top-right, bottom-right, bottom-left) and the detected pixels.
        """
        import cv2

        obj = np.asarray(object_points, dtype=float)
        img = np.asarray(image_points, dtype=float)
        if obj.ndim != 2 or obj.shape[1] != 3:
            raise WiltfitError(f"object_points must have shape (k, 3); got {obj.shape}")
        if img.ndim != 2 or img.shape != (obj.shape[0], 2):
            raise WiltfitError(f"image_points must have shape ({obj.shape[0]}, 2); got {img.shape}")
        if obj.shape[0] < 4:
            raise WiltfitError(f"need at least 4 point correspondences; got {obj.shape[0]}")
        Kn = np.asarray(K, dtype=float)
        if Kn.shape != (3, 3):
            raise WiltfitError(f"K must have shape (3, 3); got {Kn.shape}")
        flag = cv2.SOLVEPNP_IPPE if obj.shape[0] == 4 and np.allclose(obj[:, 2], 0) else cv2.SOLVEPNP_ITERATIVE
        ok, rvec, tvec = cv2.solvePnP(obj, img, Kn, None, flags=flag)
        if not ok:
            raise WiltfitError("could not estimate the camera pose from these points")
        return cls.from_matrices(Kn, rvec, tvec)


def project(camera, points: Float[ArrayLike, "k 3"]) -> Float[Array, "k 2"]:
    """Pixels ``(u, v)`` of world points (cm) seen by ``camera``. Pure JAX."""
    return camera.project(points)


def _rot_z(a):
    c, s = jnp.cos(a), jnp.sin(a)
    o, z = jnp.ones_like(a), jnp.zeros_like(a)
    return jnp.stack([jnp.stack([c, -s, z]), jnp.stack([s, c, z]), jnp.stack([z, z, o])])


def _rot_y(a):
    c, s = jnp.cos(a), jnp.sin(a)
    o, z = jnp.ones_like(a), jnp.zeros_like(a)
    return jnp.stack([jnp.stack([c, z, s]), jnp.stack([z, o, z]), jnp.stack([-s, z, c])])


def _rot_x(a):
    c, s = jnp.cos(a), jnp.sin(a)
    o, z = jnp.ones_like(a), jnp.zeros_like(a)
    return jnp.stack([jnp.stack([o, z, z]), jnp.stack([z, c, -s]), jnp.stack([z, s, c])])


def leaf_rotation(
    azimuth_deg: Float[ArrayLike, ""],
    inclination_deg: Float[ArrayLike, ""],
    roll_deg: Float[ArrayLike, ""] = 0.0,
) -> Float[Array, "3 3"]:
    """Rotation taking the leaf frame into the world: ``x_world = R @ x_leaf``.

    ``R = Rz(azimuth) @ Ry(-inclination) @ Rx(roll)``: first the leaf rolls about its midvein
    (positive lifts its left, +Y, edge), then the midvein is raised ``inclination`` degrees
    above the horizontal (positive = tip up), then turned ``azimuth`` degrees about +Z from +X
    toward +Y (in a side view, positive turns the tip away from the camera). Pure JAX; angles
    in degrees, may be traced.
    """
    az = jnp.deg2rad(jnp.asarray(azimuth_deg, dtype=float))
    inc = jnp.deg2rad(jnp.asarray(inclination_deg, dtype=float))
    roll = jnp.deg2rad(jnp.asarray(roll_deg, dtype=float))
    return _rot_z(az) @ _rot_y(-inc) @ _rot_x(roll)


def gravity_in_leaf(rotation: Float[ArrayLike, "3 3"]) -> Float[Array, "3"]:
    """World down ``(0, 0, -1)`` expressed in the leaf frame: ``R.T @ (0, 0, -1)``.

    Pass it as ``down=`` to :func:`wiltfit.pose` / ``LeafModel.deform_vertices`` so that an
    inclined leaf wilts toward the world's down.
    """
    R = jnp.asarray(rotation, dtype=float)
    return -R[2, :]
