"""The leaf model: outline, mesh, venation skeleton and binding in one object, posed by eq. (1).

:class:`LeafModel` builds everything a wilting simulation or a fit needs from a preset, an
outline or a flat scan, and deforms the mesh for per-joint wilting parameters ``t``:

>>> import numpy as np, wiltfit
>>> leaf = wiltfit.LeafModel.from_preset("cucumber", length_cm=12.0)
>>> wilted = leaf.deform(np.full(leaf.n_joints, 0.3))        # a trimesh.Trimesh
>>> bool(wilted.vertices[:, 2].min() < 0)
True

Units are centimetres; the leaf rests flat in the XY plane with its base at the origin, the
midvein along +X and +Z up.
"""

from __future__ import annotations


import numpy as np
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, Int, UInt8

from ._errors import WiltfitError
from .binding import MODES, Binding, bind
from .deform import skin
from .images import check_int, check_number
from .kinematics import pose
from .mesh import LeafMesh, subdivide, triangulate
from .outline import PRESETS, Outline, lobe_tips, preset
from .venation import Skeleton, actinodromous, check_inside, pinnate

__all__ = ["LeafModel", "PRESET_MODELS"]

# Venation and meshing of the presets, chosen to reproduce the paper's examples at the default
# settings (§7): cucumber ≈ 187 vertices / 286 triangles, a midvein of 20 segments and two
# secondaries of 4; watermelon ≈ 239 / 316, a midvein of 30 and four secondaries of 10.
PRESET_MODELS: dict[str, dict] = {
    "cucumber": dict(
        midvein_segments=20, secondaries_per_side=1, secondary_segments=4, attach=0.1,
        reach=0.8, spacing_ratio=0.0848,
    ),
    "watermelon": dict(
        midvein_segments=30, secondaries_per_side=2, secondary_segments=10, attach=0.3,
        reach=0.85, spacing_ratio=0.1,
    ),
}


#: A blade's area is at most this multiple of its midvein's length squared (the templates of 39
#: leafgen scans: 0.10-1.08; the presets 0.54-0.72).
MAX_AREA_PER_LENGTH2 = 10.0


class LeafModel:
    """A leaf ready to wilt: outline, flat mesh with UVs, venation skeleton, binding.

    Build one with :meth:`from_preset`, :meth:`from_outline` or :meth:`from_scan`.

    Attributes
    ----------
    outline : Outline
        The blade outline, cm, leaf frame.
    skeleton : Skeleton
        The venation skeleton; ``rest`` / ``parent`` are its arrays.
    leaf_mesh : LeafMesh
        The flat mesh with each joint's vertex.
    mesh : trimesh.Trimesh
        The flat rest mesh (z = 0, ``process=False``) with UVs in ``mesh.visual.uv``.
    binding : Binding
        Vertex → joint weights.
    """

    def __init__(
        self,
        outline: Outline,
        skeleton: Skeleton,
        leaf_mesh: LeafMesh,
        binding: Binding,
        *,
        uv: Float[np.ndarray, "V 2"] | None = None,
        texture=None,
    ):
        if not isinstance(outline, Outline):
            raise WiltfitError(f"outline must be an Outline; got {type(outline).__name__}")
        if not isinstance(skeleton, Skeleton):
            raise WiltfitError(f"skeleton must be a Skeleton; got {type(skeleton).__name__}")
        if not isinstance(leaf_mesh, LeafMesh):
            raise WiltfitError(f"leaf_mesh must be a LeafMesh; got {type(leaf_mesh).__name__}")
        if not isinstance(binding, Binding):
            raise WiltfitError(f"binding must be a Binding; got {type(binding).__name__}")
        V = len(leaf_mesh.vertices)
        if binding.joints.shape[0] != V:
            raise WiltfitError(f"binding must cover the {V} mesh vertices; got {binding.joints.shape[0]}")
        if binding.joints.max() >= skeleton.n_joints:
            raise WiltfitError("binding refers to joints the skeleton does not have")
        self.outline = outline
        self.skeleton = skeleton
        self.leaf_mesh = leaf_mesh
        self.binding = binding
        self.name = outline.name
        self.vertices = leaf_mesh.vertices3
        self.faces = leaf_mesh.faces
        if uv is None:
            uv, texture = _default_uv_texture(self.vertices[:, :2], outline, skeleton)
        uv = np.asarray(uv, dtype=float)
        if uv.shape != (V, 2):
            raise WiltfitError(f"uv must have shape ({V}, 2); got {uv.shape}")
        self.uv = uv
        self.texture = texture
        self._mesh = None

    @property
    def mesh(self):
        """The flat rest mesh as a ``trimesh.Trimesh`` (z = 0, ``process=False``, UVs in
        ``mesh.visual.uv``), built on first use: a fit reads ``vertices`` and ``faces`` and
        needs no trimesh."""
        if self._mesh is None:
            self._mesh = self._trimesh(self.vertices)
        return self._mesh

    def __getstate__(self):
        # the trimesh is rebuilt on demand: a pickled model (the template cache) loads without it
        state = dict(self.__dict__)
        state["_mesh"] = None
        return state

    def __setstate__(self, state):
        state = dict(state)
        state["_mesh"] = state.pop("mesh", None)  # a model pickled with its mesh as an attribute
        self.__dict__.update(state)

    # ------------------------------------------------------------------ constructors

    @classmethod
    def from_outline(
        cls,
        outline: Outline,
        *,
        venation: str | Skeleton = "pinnate",
        subdivisions: int = 0,
        min_edge_cm: float = 0.5,
        binding: str = "nearest",
        spacing_cm: float | None = None,
        smooth_k: int = 6,
        venation_kw: dict | None = None,
    ) -> "LeafModel":
        """Build a model from an outline.

        Parameters
        ----------
        outline : Outline
            The blade, cm, leaf frame (base at the origin, tip on +X).
        venation : {"pinnate", "actinodromous"} or Skeleton
            A generator from :mod:`wiltfit.venation` (with ``venation_kw``), or a ready skeleton
            whose veins must lie inside the outline.
        subdivisions : int
            Rounds of 1→4 subdivision (paper §5.1), >= 0.
        min_edge_cm : float
            Minimal edge length for subdivision, cm (edges at most twice this are not split).
        binding : {"nearest", "smooth"}
            Binding mode (paper §5.2 is ``"nearest"``).
        spacing_cm : float, optional
            Spacing of interior fill points, cm; default ``length / 12``; 0 for joints only.
        smooth_k : int
            Joints per vertex for ``binding="smooth"``.
        venation_kw : dict, optional
            Keyword arguments for the venation generator.
        """
        if not isinstance(outline, Outline):
            raise WiltfitError(f"outline must be an Outline; got {type(outline).__name__}")
        outline.validate()
        if spacing_cm is None and outline.area > MAX_AREA_PER_LENGTH2 * outline.length**2:
            # the default mesh is spaced by a twelfth of the midvein: a midvein this short for its
            # blade (base and tip found or given next to each other) would mesh into millions
            raise WiltfitError(
                f"the outline's midvein is {outline.length:.3g} cm long for a blade of {outline.area:.3g} cm²: "
                "are its base and tip right? (or give spacing_cm)"
            )
        kw = dict(venation_kw or {})
        if isinstance(venation, Skeleton):
            if kw:
                raise WiltfitError("venation_kw applies only to a named venation generator")
            check_inside(venation, outline)
            sk = venation
        elif venation == "pinnate":
            sk = pinnate(outline, **kw)
        elif venation == "actinodromous":
            sk = actinodromous(outline, **kw)
        else:
            raise WiltfitError(
                f"venation must be 'pinnate', 'actinodromous' or a Skeleton; got {venation!r}"
            )
        it = check_int(subdivisions, "subdivisions", 0)
        me = check_number(min_edge_cm, "min_edge_cm", 0.0)
        if binding not in MODES:
            raise WiltfitError(f"binding must be one of {MODES}; got {binding!r}")
        h = outline.length / 12.0 if spacing_cm is None else check_number(spacing_cm, "spacing_cm", 0.0)
        lm = triangulate(outline, sk, spacing_cm=h)
        if it:
            lm = subdivide(lm, it, me)
        b = bind(lm, binding, k=smooth_k)
        return cls(outline, sk, lm, b)

    @classmethod
    def from_preset(
        cls,
        name: str,
        *,
        length_cm: float = 12.0,
        width_cm: float | None = None,
        subdivisions: int = 0,
        min_edge_cm: float = 0.5,
        binding: str = "nearest",
        spacing_cm: float | None = None,
        venation: str | Skeleton | None = None,
        smooth_k: int = 6,
    ) -> "LeafModel":
        """A preset leaf: ``"cucumber"`` (cordate, shallow lobes) or ``"watermelon"`` (deeply
        lobed), ``length_cm`` from base to tip.

        At the defaults the meshes match the paper's examples (§7): cucumber about 187
        vertices / 286 triangles with a midvein of 20 segments and two secondaries of 4,
        watermelon about 239 / 316 with a midvein of 30 and four secondaries of 10, aimed at
        the lateral lobes.

        Parameters
        ----------
        name : {"cucumber", "watermelon"}
        length_cm : float
            Base-to-tip length, cm.
        width_cm : float, optional
            Blade width, cm; default from the preset's proportions.
        subdivisions, min_edge_cm, binding, spacing_cm, smooth_k
            As for :meth:`from_outline`.
        venation : str or Skeleton, optional
            Replace the preset's venation.
        """
        if not isinstance(name, str) or name not in PRESET_MODELS:
            raise WiltfitError(f"preset name must be one of {sorted(PRESET_MODELS)}; got {name!r}")
        L = check_number(length_cm, "length_cm", 0.0, lo_open=True)
        kw = {} if width_cm is None else {"width_cm": width_cm}
        outline = preset(name, length_cm=L, **kw)
        spec = PRESET_MODELS[name]
        if venation is None:
            ns = spec["secondaries_per_side"]
            c = np.array([PRESETS[name]["center"] * L, 0.0])
            tips = lobe_tips(outline, c, ns)  # L..., R...
            ends = np.stack([tips[: len(tips) // 2], tips[len(tips) // 2 :]], 1).reshape(-1, 2)
            venation = pinnate(
                outline,
                midvein_segments=spec["midvein_segments"],
                secondaries_per_side=ns,
                secondary_segments=spec["secondary_segments"],
                first=spec["attach"],
                last=spec["attach"],
                reach=spec["reach"],
                ends=ends,
            )
        h = spec["spacing_ratio"] * L if spacing_cm is None else spacing_cm
        return cls.from_outline(
            outline, venation=venation, subdivisions=subdivisions, min_edge_cm=min_edge_cm,
            binding=binding, spacing_cm=h, smooth_k=smooth_k,
        )

    @classmethod
    def from_scan(
        cls,
        image: UInt8[np.ndarray, "H W 3"],
        *,
        px_per_cm: float,
        base: tuple[float, float] | None = None,
        tip: tuple[float, float] | None = None,
        **kw,
    ) -> "LeafModel":
        """Build a model from a flat top-view scan of a leaf, textured with the scan.

        The outline and venation type come from :func:`wiltfit.scan.template_from_scan`; the
        mesh's UVs map each rest vertex to its scan pixel centre (``(u + ½) / W``, ``1 - (v + ½) / H``) and the
        scan becomes the texture, so exported GLB files show the real leaf.

        Parameters
        ----------
        image : (H, W, 3) uint8
            RGB scan, leaf on a plain background.
        px_per_cm : float
            Scan scale, pixels per cm.
        base, tip : (u, v) pixels, optional
            Leaf base and tip in the scan; found automatically when absent.
        **kw
            ``venation``, ``subdivisions``, ``min_edge_cm``, ``binding``, ``spacing_cm``,
            ``smooth_k``, ``venation_kw`` go to :meth:`from_outline`; the rest to
            ``template_from_scan``.
        """
        from PIL import Image

        from .scan import template_from_scan

        model_keys = {"venation", "subdivisions", "min_edge_cm", "binding", "spacing_cm", "smooth_k", "venation_kw"}
        mkw = {k: kw.pop(k) for k in list(kw) if k in model_keys}
        tpl = template_from_scan(image, px_per_cm=px_per_cm, base=base, tip=tip, **kw)
        if "venation" not in mkw:
            mkw["venation"] = tpl.venation
            # The template's own vein ends (e.g. primaries aimed at lobe tips the base can see)
            # fit a real leaf better than the generator's defaults.
            if getattr(tpl, "venation_kw", None):
                mkw.setdefault("venation_kw", dict(tpl.venation_kw))
        m = cls.from_outline(tpl.outline, **mkw)
        img = np.asarray(tpl.image)
        H, W = img.shape[:2]
        px = np.asarray(tpl.leaf_to_pixel(m.vertices[:, :2]), dtype=float)
        # Pixel (u, v) is the centre of the texel spanning [u, u + 1) x [v, v + 1).
        uv = np.column_stack([(px[:, 0] + 0.5) / W, 1.0 - (px[:, 1] + 0.5) / H])
        return cls(m.outline, m.skeleton, m.leaf_mesh, m.binding, uv=uv, texture=Image.fromarray(img))

    # ------------------------------------------------------------------ properties

    @property
    def rest(self) -> Float[np.ndarray, "n 3"]:
        """Skeleton rest joint positions, cm."""
        return self.skeleton.rest

    @property
    def parent(self) -> Int[np.ndarray, " n"]:
        """Skeleton parent array (``parent[0] == -1``)."""
        return self.skeleton.parent

    @property
    def n_joints(self) -> int:
        return self.skeleton.n_joints

    @property
    def tip_joint(self) -> int:
        """Index of the midvein's tip joint."""
        return int(self.skeleton.vein_joints(0)[-1])

    @property
    def length_cm(self) -> float:
        """Base-to-tip length, cm."""
        return self.outline.length

    @property
    def flat_area_cm2(self) -> float:
        """Area of the flat mesh, cm²."""
        return self.leaf_mesh.area

    def __repr__(self) -> str:
        return (
            f"LeafModel({self.name!r}, length_cm={self.length_cm:.3g}, joints={self.n_joints}, "
            f"vertices={len(self.vertices)}, faces={len(self.faces)}, binding={self.binding.mode!r})"
        )

    # ------------------------------------------------------------------ deformation

    def pose(
        self, t: Float[ArrayLike, " n"], *, down: Float[ArrayLike, "3"] | None = None
    ) -> tuple[Float[Array, "n 3"], Float[Array, "n 3 3"]]:
        """Posed joints ``(positions, rotations)`` for per-joint ``t`` (see :func:`wiltfit.pose`)."""
        return _pose_jit(self.skeleton.rest, self.skeleton.parent, self._check_t(t), _down(down))

    def _check_t(self, t):
        t = jnp.asarray(t)
        if t.shape != (self.n_joints,):
            raise WiltfitError(f"t must have shape ({self.n_joints},); got {t.shape}")
        if not jnp.issubdtype(t.dtype, jnp.floating):
            t = t.astype(float)
        return t

    def deform_vertices(
        self, t: Float[ArrayLike, " n"], *, down: Float[ArrayLike, "3"] | None = None
    ) -> Float[Array, "V 3"]:
        """Deformed vertex positions for per-joint wilting parameters ``t``, cm.

        Pure JAX: differentiable and usable under ``jit``, ``vmap``, ``grad`` and ``jacfwd``,
        with ``t`` and ``down`` traced.

        Parameters
        ----------
        t : (n,) float
            Per-joint wilting parameter (0 = rest, 1 = bone straight down); ``t[0]`` unused.
        down : (3,) float, optional
            Gravity in the leaf frame; default ``(0, 0, -1)``.
        """
        b = self.binding
        return _deform_jit(
            self.skeleton.rest, self.skeleton.parent, self._check_t(t), _down(down),
            self.vertices, b.joints, b.weights,
        )

    def deform(
        self, t: Float[ArrayLike, " n"], *, down: Float[ArrayLike, "3"] | None = None
    ):
        """The deformed leaf as a new ``trimesh.Trimesh``: same faces, UVs and texture."""
        v = np.asarray(self.deform_vertices(t, down=down), dtype=float)
        return self._trimesh(v)

    def mesh_with_vertices(self, vertices: Float[ArrayLike, "V 3"]):
        """The template's mesh with other vertex positions (cm): a new ``trimesh.Trimesh``
        with the same faces, UVs and texture (e.g. a fitted leaf in the world frame)."""
        v = np.asarray(vertices, dtype=float)
        if v.shape != self.vertices.shape:
            raise WiltfitError(f"vertices must have shape {self.vertices.shape}; got {v.shape}")
        return self._trimesh(v)

    def _trimesh(self, vertices: np.ndarray):
        import trimesh
        from trimesh.visual import TextureVisuals

        visual = TextureVisuals(uv=self.uv.copy(), image=self.texture)
        return trimesh.Trimesh(vertices=vertices, faces=self.faces.copy(), visual=visual, process=False)


# One compiled function for every model of the same sizes: the tree goes in as a traced array, so
# pose takes its scan path (compiles in ~1-2 s and runs faster than the level-unrolled one here).
def _pose_fn(rest, parent, t, down):
    return pose(rest, parent, t, down=down)


def _deform_fn(rest, parent, t, down, vertices, joints, weights):
    P, R = pose(rest, parent, t, down=down)
    return skin(P, R, rest, vertices, joints, weights)


_pose_jit = jax.jit(_pose_fn)
_deform_jit = jax.jit(_deform_fn)


def _down(down):
    if down is None:
        return jnp.array([0.0, 0.0, -1.0])
    d = jnp.asarray(down)
    if d.shape != (3,):
        raise WiltfitError(f"down must have shape (3,); got {d.shape}")
    return d


def _default_uv_texture(xy: np.ndarray, outline: Outline, skeleton: Skeleton, size: int = 256):
    """UVs from the leaf's bounding box (aspect kept) and a drawn leaf-green texture with veins."""
    from PIL import Image, ImageDraw

    ring = outline.polygon()
    lo = ring.min(axis=0)
    span = float(np.ptp(ring, axis=0).max())
    uv = (xy - lo) / span

    def px(p):
        q = (np.asarray(p) - lo) / span
        return [(float(a * (size - 1)), float((1.0 - b) * (size - 1))) for a, b in q]

    img = Image.new("RGB", (size, size), (240, 240, 230))
    draw = ImageDraw.Draw(img)
    draw.polygon(px(ring), fill=(70, 135, 50))
    for i in range(1, skeleton.n_joints):
        a, b = skeleton.rest[skeleton.parent[i], :2], skeleton.rest[i, :2]
        width = 3 if skeleton.vein[i] == 0 else 2
        draw.line(px([a, b]), fill=(150, 190, 110), width=width)
    return uv, img
