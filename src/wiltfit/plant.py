"""Plants (paper §7): several leaf instances on a stem, deformed together.

A :class:`LeafInstance` is one leaf — its skeleton, flat rest mesh with UVs and binding, in its
own leaf frame (base at the origin, midvein on +X, cm) — plus a rigid placement on the plant: the
attachment point, an azimuth about +Z and an inclination of the midvein above the horizontal
(:func:`wiltfit.camera.leaf_rotation`). Each leaf wilts toward the world's down expressed in its
own frame, ``R_leafᵀ (0, 0, -1)``.

A :class:`Plant` is a tuple of instances and an optional (static) stem. Its
:meth:`Plant.deformer` is one ``jit``-compiled function from the concatenated per-joint ``t`` of
all leaves to every leaf vertex in world coordinates, with the hard constraints of
:mod:`wiltfit.constraints` applied; ``jax.vmap`` it over frames.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Float, Int

from ._errors import WiltfitError
from .camera import leaf_rotation
from .constraints import constrained_pose
from .deform import skin
from .kinematics import check_tree

__all__ = ["LeafInstance", "LeafPoses", "Plant", "strip_leaf", "cucumber_plant"]


@dataclass(frozen=True, eq=False)
class LeafInstance:
    """One leaf placed on a plant.

    Attributes
    ----------
    rest : (n, 3) float
        Skeleton joint rest positions, cm, leaf frame.
    parent : (n,) int
        Skeleton tree (``parent[0] == -1``, ``parent[i] < i``).
    vein : (n,) int
        Vein of each joint.
    vertices : (V, 3) float
        Flat rest mesh vertices, cm, leaf frame.
    faces : (F, 3) int
        Mesh triangles.
    uv : (V, 2) float
        Texture coordinates, fixed at rest.
    joints, weights : (V, k) int, (V, k) float
        Binding of each vertex to skeleton joints.
    position : (3,) float
        Attachment point of the leaf base on the plant, cm, world (+Z up).
    azimuth_deg, inclination_deg, roll_deg : float
        Turn of the midvein about +Z from +X, its rise above the horizontal (tip up > 0) and the
        blade's roll about the midvein (left, +Y, edge up > 0), degrees.
    name : str
        A label.
    """

    rest: Float[np.ndarray, "n 3"]
    parent: Int[np.ndarray, " n"]
    vein: Int[np.ndarray, " n"]
    vertices: Float[np.ndarray, "V 3"]
    faces: Int[np.ndarray, "F 3"]
    uv: Float[np.ndarray, "V 2"]
    joints: Int[np.ndarray, "V k"]
    weights: Float[np.ndarray, "V k"]
    position: Float[np.ndarray, "3"] = field(default_factory=lambda: np.zeros(3))
    azimuth_deg: float = 0.0
    inclination_deg: float = 0.0
    roll_deg: float = 0.0
    name: str = "leaf"

    def __post_init__(self):
        rest = np.asarray(self.rest, dtype=float)
        if rest.ndim != 2 or rest.shape[1] != 3:
            raise WiltfitError(f"rest must have shape (n, 3); got {rest.shape}")
        parent = check_tree(self.parent)
        n = rest.shape[0]
        if parent.shape[0] != n:
            raise WiltfitError(f"parent must have shape ({n},); got {parent.shape}")
        vein = np.asarray(self.vein, dtype=np.int64)
        if vein.shape != (n,):
            raise WiltfitError(f"vein must have shape ({n},); got {vein.shape}")
        V = np.asarray(self.vertices, dtype=float)
        if V.ndim != 2 or V.shape[1] != 3:
            raise WiltfitError(f"vertices must have shape (V, 3); got {V.shape}")
        F = np.asarray(self.faces)
        if F.ndim != 2 or F.shape[1] != 3:
            raise WiltfitError(f"faces must have shape (F, 3); got {F.shape}")
        if not np.issubdtype(F.dtype, np.integer) or F.min() < 0 or F.max() >= V.shape[0]:
            raise WiltfitError(f"faces must be integer indices into the {V.shape[0]} vertices")
        uv = np.asarray(self.uv, dtype=float)
        if uv.shape != (V.shape[0], 2):
            raise WiltfitError(f"uv must have shape ({V.shape[0]}, 2); got {uv.shape}")
        J = np.asarray(self.joints)
        W = np.asarray(self.weights, dtype=float)
        if J.ndim != 2 or J.shape[0] != V.shape[0]:
            raise WiltfitError(f"joints must have shape ({V.shape[0]}, k); got {J.shape}")
        if W.shape != J.shape:
            raise WiltfitError(f"weights must have shape {J.shape}; got {W.shape}")
        if not np.issubdtype(J.dtype, np.integer) or J.min() < 0 or J.max() >= n:
            raise WiltfitError(f"joints must be integer indices into the {n} skeleton joints")
        pos = np.asarray(self.position, dtype=float)
        if pos.shape != (3,):
            raise WiltfitError(f"position must have shape (3,); got {pos.shape}")
        for nm in ("azimuth_deg", "inclination_deg", "roll_deg"):
            val = getattr(self, nm)
            if not np.isfinite(val):
                raise WiltfitError(f"{nm} must be finite; got {val}")
            object.__setattr__(self, nm, float(val))
        arrays = dict(rest=rest, parent=parent, vein=vein, vertices=V, faces=F.astype(np.int64),
                      uv=uv, joints=J.astype(np.int64), weights=W, position=pos)
        with jax.ensure_compile_time_eval():  # concrete even when first used under jit
            rot = np.array(leaf_rotation(self.azimuth_deg, self.inclination_deg, self.roll_deg))
        arrays["_rotation"] = rot
        for nm, a in arrays.items():
            a.setflags(write=False)
            object.__setattr__(self, nm, a)

    @classmethod
    def from_model(
        cls,
        model,
        *,
        position: Sequence[float] = (0.0, 0.0, 0.0),
        azimuth_deg: float = 0.0,
        inclination_deg: float = 0.0,
        roll_deg: float = 0.0,
        name: str | None = None,
    ) -> "LeafInstance":
        """Place a :class:`wiltfit.LeafModel` on a plant (its mesh, skeleton and binding)."""
        mesh = model.mesh
        uv = getattr(getattr(mesh, "visual", None), "uv", None)
        if uv is None:
            uv = np.zeros((len(mesh.vertices), 2))
        return cls(
            rest=np.asarray(model.rest), parent=np.asarray(model.parent),
            vein=np.asarray(model.skeleton.vein), vertices=np.asarray(mesh.vertices),
            faces=np.asarray(mesh.faces), uv=np.asarray(uv), joints=np.asarray(model.binding.joints),
            weights=np.asarray(model.binding.weights), position=np.asarray(position, dtype=float),
            azimuth_deg=azimuth_deg, inclination_deg=inclination_deg, roll_deg=roll_deg,
            name=name or getattr(getattr(model, "outline", None), "name", "leaf"),
        )

    @property
    def n_joints(self) -> int:
        return int(self.rest.shape[0])

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    @property
    def rotation(self) -> Float[np.ndarray, "3 3"]:
        """Leaf frame → world rotation, ``x_world = position + R @ x_leaf``."""
        return self._rotation

    @property
    def down(self) -> Float[np.ndarray, "3"]:
        """World gravity ``(0, 0, -1)`` in this leaf's frame."""
        return -self._rotation[2, :]  # R^T (0, 0, -1), as camera.gravity_in_leaf

    @property
    def vertex_joint(self) -> Int[np.ndarray, " V"]:
        """The joint each vertex mostly follows."""
        return self.joints[np.arange(self.n_vertices), np.argmax(self.weights, axis=1)]

    def leaf_deformer(self, *, max_droop_cm=None, min_angle_deg=None):
        """``f(t) -> (t_used, vertices)`` in the leaf frame (pure JAX, not yet jitted)."""
        rest, parent, vein, down = self.rest, self.parent, self.vein, self.down
        X, J, W = self.vertices, self.joints, self.weights

        def f(t):
            t, P, R = constrained_pose(rest, parent, t, vein=vein, max_droop_cm=max_droop_cm,
                                       min_angle_deg=min_angle_deg, down=down)
            return t, skin(P, R, rest, X, J, W)

        return f


def strip_leaf(
    length_cm: float = 10.0,
    width_cm: float = 3.0,
    *,
    n_joints: int = 11,
    nx: int = 20,
    ny: int = 4,
    **placement,
) -> LeafInstance:
    """A strap-shaped leaf (like a grass blade): a rectangle with a midvein chain.

    Handy for tests and examples: ``nx × ny`` quads split into triangles, a midvein of
    ``n_joints`` joints from ``(0, 0, 0)`` to ``(length_cm, 0, 0)``, every vertex bound to the
    nearest midvein joint (the paper's banding). ``placement`` goes to :class:`LeafInstance`.
    """
    if n_joints < 2 or nx < 1 or ny < 1:
        raise WiltfitError("strip_leaf needs n_joints >= 2, nx >= 1 and ny >= 1")
    if not (length_cm > 0 and width_cm > 0):
        raise WiltfitError(f"length_cm and width_cm must be > 0; got {length_cm}, {width_cm}")
    xs = np.linspace(0.0, length_cm, nx + 1)
    ys = np.linspace(-width_cm / 2, width_cm / 2, ny + 1)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    V = np.column_stack([X.ravel(), Y.ravel(), np.zeros(X.size)])
    k = np.arange(nx * (ny + 1)).reshape(nx, ny + 1)[:, :ny].ravel()
    F = np.concatenate([np.stack([k, k + ny + 1, k + ny + 2], 1), np.stack([k, k + ny + 2, k + 1], 1)])
    rest = np.column_stack([np.linspace(0, length_cm, n_joints), np.zeros((n_joints, 2))])
    joint = np.argmin(np.abs(V[:, :1] - rest[None, :, 0]), axis=1)
    uv = np.column_stack([V[:, 0] / length_cm, (V[:, 1] + width_cm / 2) / width_cm])
    return LeafInstance(
        rest=rest, parent=np.arange(-1, n_joints - 1), vein=np.zeros(n_joints, dtype=np.int64),
        vertices=V, faces=F, uv=uv, joints=joint[:, None], weights=np.ones((len(V), 1)),
        **placement,
    )


@dataclass(frozen=True, eq=False)
class LeafPoses:
    """Leaves of a plant posed through one program (:meth:`Plant.leaf_poses`).

    ``pure(leaf, t)`` is the traced function; calling the object runs it jitted.
    """

    pure: object
    n_joints: int
    n_vertices: int

    def __post_init__(self):
        object.__setattr__(self, "_jit", jax.jit(self.pure))

    def __call__(self, leaf, t):
        return self._jit(leaf, t)


@dataclass(frozen=True, eq=False)
class Plant:
    """Leaf instances on a stem.

    Attributes
    ----------
    leaves : tuple of LeafInstance
        The leaves, concatenated in this order in every plant-wide array (joints, vertices).
    stem_height_cm : float
        Height of a static stem cylinder from the origin up +Z (0: no stem).
    stem_radius_cm : float
        Its radius.
    """

    leaves: tuple[LeafInstance, ...]
    stem_height_cm: float = 0.0
    stem_radius_cm: float = 0.4

    def __post_init__(self):
        leaves = tuple(self.leaves)
        if not leaves or not all(isinstance(x, LeafInstance) for x in leaves):
            raise WiltfitError("leaves must be a non-empty sequence of LeafInstance")
        if not (self.stem_height_cm >= 0 and self.stem_radius_cm > 0):
            raise WiltfitError("stem_height_cm must be >= 0 and stem_radius_cm > 0")
        object.__setattr__(self, "leaves", leaves)
        object.__setattr__(self, "_leaf_poses", {})  # compiled poses, by constraint limits
        object.__setattr__(self, "_cache", {})

    @property
    def n_joints(self) -> int:
        """Total skeleton joints of all leaves."""
        return sum(x.n_joints for x in self.leaves)

    @property
    def joint_slices(self) -> list[slice]:
        """Where each leaf's joints sit in a plant-wide ``t``."""
        ends = np.cumsum([0] + [x.n_joints for x in self.leaves])
        return [slice(int(a), int(b)) for a, b in zip(ends[:-1], ends[1:])]

    @property
    def vertex_slices(self) -> list[slice]:
        """Where each leaf's vertices sit in a plant-wide vertex array."""
        ends = np.cumsum([0] + [x.n_vertices for x in self.leaves])
        return [slice(int(a), int(b)) for a, b in zip(ends[:-1], ends[1:])]

    def stem(self):
        """The static stem as a ``trimesh.Trimesh`` (world, cm), or ``None``. A new copy."""
        if self.stem_height_cm <= 0:
            return None
        if "stem" not in self._cache:  # built once: every frame of an animation asks for it
            import trimesh

            s = trimesh.creation.cylinder(radius=self.stem_radius_cm, height=self.stem_height_cm,
                                          sections=12)
            s.apply_translation([0.0, 0.0, self.stem_height_cm / 2])
            self._cache["stem"] = s
        return self._cache["stem"].copy()

    @property
    def leaf_faces(self) -> Int[np.ndarray, "F 3"]:
        """All leaf triangles, indexing the plant-wide leaf vertex array."""
        offs = [s.start for s in self.vertex_slices]
        return np.concatenate([x.faces + o for x, o in zip(self.leaves, offs)])

    @property
    def leaf_uv(self) -> Float[np.ndarray, "V 2"]:
        return np.concatenate([x.uv for x in self.leaves])

    @property
    def n_vertices(self) -> int:
        """Vertices of all leaves plus the stem."""
        s = self.stem()
        return sum(x.n_vertices for x in self.leaves) + (0 if s is None else len(s.vertices))

    @property
    def n_faces(self) -> int:
        """Triangles of all leaves plus the stem."""
        s = self.stem()
        return sum(x.n_faces for x in self.leaves) + (0 if s is None else len(s.faces))

    def rest_vertices(self) -> Float[np.ndarray, "V 3"]:
        """Leaf vertices at rest, world cm."""
        return np.concatenate([x.position + x.vertices @ x.rotation.T for x in self.leaves])

    def deformer(self, *, max_droop_cm: float | None = None, min_angle_deg: float | None = None):
        """A jitted ``f(t) -> (t_used, vertices)`` for the whole plant.

        ``t`` is ``(n_joints,)`` (leaves concatenated), ``t_used`` the same after the hard
        constraints, ``vertices`` all leaf vertices ``(V, 3)`` in world cm. Pure JAX: wrap in
        ``jax.vmap`` for many frames at once. All leaves go through one program
        (:meth:`leaf_poses`), which compiles as fast as one leaf.
        """
        poses = self.leaf_poses(max_droop_cm=max_droop_cm, min_angle_deg=min_angle_deg)
        n = poses.n_joints
        ids = np.arange(len(self.leaves))
        t_leaf = np.concatenate([np.full(x.n_joints, i) for i, x in enumerate(self.leaves)])
        t_slot = np.concatenate([np.arange(x.n_joints) for x in self.leaves])
        v_leaf = np.concatenate([np.full(x.n_vertices, i) for i, x in enumerate(self.leaves)])
        v_slot = np.concatenate([np.arange(x.n_vertices) for x in self.leaves])
        pose = poses.pure

        def f(t):
            t = jnp.asarray(t)
            padded = jnp.zeros((ids.size, n), dtype=t.dtype).at[t_leaf, t_slot].set(t)
            tu, V = pose(ids, padded)
            return tu[t_leaf, t_slot], V[v_leaf, v_slot]

        return jax.jit(f)

    def leaf_poses(self, *, max_droop_cm: float | None = None, min_angle_deg: float | None = None):
        """Any leaves of the plant in any poses at once, through one program.

        Returns a :class:`LeafPoses`: ``poses(leaf, t) -> (t_used, vertices)`` for ``leaf (m,)``
        int (which leaf each pose is of) and ``t (m, n_joints)`` (each leaf's ``t`` padded to
        the plant's largest leaf); ``t_used`` has the same shape, ``vertices (m, n_vertices, 3)``
        world cm (padded to the largest leaf too). The leaves' skeletons, meshes and placements
        are data of one traced leaf program, so it compiles once for every leaf; calls of one
        shape ``m`` reuse it. The same limits give the same object (compiled once per plant).
        """
        from .constraints import pose_with_plan, stacked_plans

        key = (max_droop_cm, min_angle_deg)
        if key in self._leaf_poses:
            return self._leaf_poses[key]

        leaves = self.leaves
        plan, n, limits = stacked_plans([(x.rest, x.parent, x.vein) for x in leaves],
                                        max_droop_cm=max_droop_cm, min_angle_deg=min_angle_deg)
        nv = max(x.n_vertices for x in leaves)
        k = max(x.joints.shape[1] for x in leaves)
        X = np.zeros((len(leaves), nv, 3))
        J = np.zeros((len(leaves), nv, k), dtype=np.int64)
        W = np.zeros((len(leaves), nv, k))
        rest = np.zeros((len(leaves), n, 3))
        for i, x in enumerate(leaves):  # padding vertices have no weight: they stay at 0
            X[i, : x.n_vertices] = x.vertices
            J[i, : x.n_vertices, : x.joints.shape[1]] = x.joints
            W[i, : x.n_vertices, : x.joints.shape[1]] = x.weights
            rest[i, : x.n_joints] = x.rest
        down = np.stack([x.down / np.linalg.norm(x.down) for x in leaves])
        R = np.stack([x.rotation for x in leaves])
        p = np.stack([x.position for x in leaves])

        plan = {key: jnp.asarray(a) for key, a in plan.items()}
        down, R, p = jnp.asarray(down), jnp.asarray(R), jnp.asarray(p)
        X, J, W, rest = jnp.asarray(X), jnp.asarray(J), jnp.asarray(W), jnp.asarray(rest)

        def one(i, t):
            t_used, P, Rj = pose_with_plan({key: a[i] for key, a in plan.items()}, t,
                                           down[i].astype(t.dtype), limits)
            v = skin(P, Rj, rest[i], X[i], J[i], W[i])
            return t_used, p[i] + v @ R[i].T

        def pure(leaf, t):
            return jax.vmap(one)(jnp.asarray(leaf), jnp.asarray(t))

        poses = LeafPoses(pure=pure, n_joints=n, n_vertices=nv)
        self._leaf_poses[key] = poses
        return poses

    def mesh(self, leaf_vertices: Float[np.ndarray, "V 3"] | None = None):
        """The plant as one ``trimesh.Trimesh`` (leaves then stem) for given leaf vertices."""
        import trimesh

        V = self.rest_vertices() if leaf_vertices is None else np.asarray(leaf_vertices)
        F = self.leaf_faces
        uv = self.leaf_uv
        s = self.stem()
        if s is not None:
            F = np.concatenate([F, np.asarray(s.faces) + len(V)])
            uv = np.concatenate([uv, np.zeros((len(s.vertices), 2))])
            V = np.concatenate([V, np.asarray(s.vertices)])
        return trimesh.Trimesh(V, F, process=False,
                               visual=trimesh.visual.TextureVisuals(uv=uv))


def cucumber_plant(
    *, length_cm: float = 12.0, target_vertices: int = 4000, binding: str = "nearest"
) -> Plant:
    """Three cucumber leaves of different skeletons on a stem, like the paper's Figure 7.

    The leaves are :class:`wiltfit.LeafModel` cucumber presets of different lengths and width
    ratios (so three different skeletons, each with the same three veins: midvein and two
    secondaries), attached at increasing heights up a static stem, turned 137.5° apart (the
    golden angle) and inclined a little above the horizontal; about ``target_vertices``
    vertices in all (the paper's plant has 4082). The lowest leaf is the largest.

    Parameters
    ----------
    length_cm : float
        Length of the lowest (largest) leaf, cm; the others are 85 % and 70 % of it.
    target_vertices : int
        Approximate total number of leaf vertices.
    binding : {"nearest", "smooth"}
        Binding of the leaf meshes (the paper's banding is ``"nearest"``).
    """
    from .model import LeafModel

    if not (np.isfinite(length_cm) and length_cm > 0):
        raise WiltfitError(f"length_cm must be > 0; got {length_cm}")
    if not (isinstance(target_vertices, (int, np.integer)) and target_vertices >= 300):
        raise WiltfitError(f"target_vertices must be an integer >= 300; got {target_vertices!r}")
    scales = (1.0, 0.85, 0.7)
    widths = (1.0, 1.1, 0.9)
    heights = (0.35, 0.65, 0.95)  # fractions of the stem height, below the top
    stem = 1.6 * length_cm
    # mesh fill spacing ∝ leaf length keeps the vertex count per leaf the same for every size:
    # 0.025 L gives about 1330 vertices for the cucumber outline
    spacing = 0.025 * np.sqrt(1330.0 / (target_vertices / 3.0))
    leaves = []
    for k, (s, w, h) in enumerate(zip(scales, widths, heights)):
        L = length_cm * s
        model = LeafModel.from_preset("cucumber", length_cm=L, width_cm=w * L,
                                      spacing_cm=spacing * L, binding=binding)
        az = 137.5 * k
        r = 0.3 * np.array([np.cos(np.radians(az)), np.sin(np.radians(az)), 0.0])
        leaves.append(LeafInstance.from_model(
            model, position=r + [0.0, 0.0, h * stem], azimuth_deg=az,
            inclination_deg=20.0 - 5.0 * k, name=f"cucumber_{k}",
        ))
    return Plant(tuple(leaves), stem_height_cm=stem, stem_radius_cm=0.03 * length_cm)
