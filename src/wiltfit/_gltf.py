"""GLB writing: the one glTF 2.0 binary writer behind every GLB wiltfit writes.

:func:`wiltfit.export.save_mesh` (a leaf mesh: a template's flat rest mesh, a deformed or fitted
leaf) and :func:`wiltfit.animate.write_glb` (a morph-target animation) both describe what they
write as :class:`Part` s (one mesh each) and hand them to :func:`glb_bytes`.

What every GLB gets:

* the vertex data as wiltfit has them (cm, +Z up) under one root node whose rotation (−90° about
  X: +Z → +Y, +Y → −Z, +X stays) and scale (0.01) put them in glTF's frame (metres, +Y up), so a
  viewer shows the leaf upright and life-size;
* UVs as ``TEXCOORD_0`` (glTF's v axis points down, so ``v`` is stored as ``1 - v``, as trimesh
  reads and writes it) and, where a part has one, its texture image embedded as a PNG;
* double-sided materials (a curled blade shows its underside), metallic 0;
* POSITION ``min``/``max`` and a ``target`` on every vertex and index buffer view, so the file
  passes the Khronos glTF validator without errors or warnings.
"""

from __future__ import annotations

import io
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from jaxtyping import Float, Int

from . import _atomic
from ._errors import WiltfitError

#: The root node's rotation (x, y, z, w): −90° about X takes wiltfit's +Z up to glTF's +Y up.
ROOT_ROTATION = (-math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5))
#: The root node's scale: centimetres to glTF's metres.
ROOT_SCALE = 0.01
#: The colour of a leaf without a texture (linear RGBA).
LEAF_GREEN = (0.30, 0.55, 0.20, 1.0)

# glTF's enumerations (the spec's numbers).
_FLOAT, _UNSIGNED_INT = 5126, 5125
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
_LINEAR, _LINEAR_MIPMAP_LINEAR, _CLAMP_TO_EDGE = 9729, 9987, 33071


@dataclass(frozen=True, eq=False)
class Part:
    """One mesh of a GLB, in wiltfit's frame.

    Attributes
    ----------
    name : str
        The mesh's and its node's name.
    vertices : (V, 3) float
        cm, +Z up (frame 0 of an animation).
    faces : (F, 3) int
        Triangles, counter-clockwise seen from the front.
    uv : (V, 2) float, optional
        Texture coordinates, v up (as in trimesh and :class:`wiltfit.LeafModel`).
    texture : PIL.Image.Image, optional
        The part's texture (e.g. the leaf's scan); the material's colour when absent.
    color : (4,) float
        Linear RGBA base colour of an untextured part.
    roughness : float
        The material's roughness.
    targets : (K, V, 3) float, optional
        Morph targets as the positions of the vertices in each key frame (cm, +Z up).
    target_names : sequence of str, optional
        One name per target (kept in the mesh's ``extras.targetNames``, which three.js and
        Blender read).
    """

    name: str
    vertices: Float[np.ndarray, "V 3"]
    faces: Int[np.ndarray, "F 3"]
    uv: Float[np.ndarray, "V 2"] | None = None
    texture: object | None = None
    color: tuple[float, float, float, float] = LEAF_GREEN
    roughness: float = 0.8
    targets: Float[np.ndarray, "K V 3"] | None = None
    target_names: Sequence[str] | None = None


@dataclass(frozen=True, eq=False)
class MorphAnimation:
    """An animation that shows a part's morph targets one after the other.

    Attributes
    ----------
    name : str
        The animation's name.
    part : int
        Index of the part (in the list given to :func:`glb_bytes`) whose targets it plays.
    times : (K,) float
        Seconds at which target ``k`` shows fully (strictly increasing); linear in between.
    """

    name: str
    part: int
    times: Float[np.ndarray, " K"]


def _finite(name: str, a: np.ndarray) -> np.ndarray:
    if not np.all(np.isfinite(a)):
        raise WiltfitError(f"{name} contains NaN or infinite values; a GLB cannot hold them")
    return a


def _png(image) -> bytes:
    """``image`` as PNG bytes, RGB (RGBA if it has transparency), with no colour-space chunks."""
    from PIL import Image

    if not isinstance(image, Image.Image):
        image = Image.fromarray(np.asarray(image))
    alpha = "A" in image.getbands() or "transparency" in image.info
    # A fresh image from the pixels: no ICC profile or gamma chunk rides along (the validator
    # warns about those, and glTF textures are sRGB by definition).
    pixels = np.asarray(image.convert("RGBA" if alpha else "RGB"))
    buf = io.BytesIO()
    Image.fromarray(pixels).save(buf, format="PNG")
    return buf.getvalue()


class _Blob:
    """The GLB's binary chunk and the buffer views and accessors into it."""

    def __init__(self):
        import pygltflib as g

        self.g = g
        self.data = bytearray()
        self.views: list = []
        self.accessors: list = []

    def view(self, data: bytes, target: int | None) -> int:
        while len(self.data) % 4:
            self.data.append(0)
        self.views.append(self.g.BufferView(buffer=0, byteOffset=len(self.data), byteLength=len(data), target=target))
        self.data.extend(data)
        return len(self.views) - 1

    def accessor(self, array: np.ndarray, acc_type: str, target: int | None, *, minmax: bool = False) -> int:
        ctype = _FLOAT if array.dtype == np.float32 else _UNSIGNED_INT
        v = self.view(np.ascontiguousarray(array).tobytes(), target)
        count = int(array.shape[0])
        acc = self.g.Accessor(bufferView=v, componentType=ctype, count=count, type=acc_type)
        if minmax:
            flat = array.reshape(count, -1)
            acc.min = [x.item() for x in flat.min(axis=0)]
            acc.max = [x.item() for x in flat.max(axis=0)]
        self.accessors.append(acc)
        return len(self.accessors) - 1


def glb_bytes(
    parts: Sequence[Part],
    *,
    root_name: str = "leaf",
    animation: MorphAnimation | None = None,
    extras: dict | None = None,
) -> bytes:
    """The GLB holding ``parts`` (one mesh and node each, under the root node) as bytes.

    Parameters
    ----------
    parts : sequence of Part
        The meshes; node ``i + 1`` shows part ``i`` (node 0 is the root).
    root_name : str
        The root node's name.
    animation : MorphAnimation, optional
        Plays one part's morph targets (an animation channel on its node's ``weights``).
    extras : dict, optional
        The asset's ``extras`` (JSON); a note on the units is always added.

    Raises
    ------
    WiltfitError
        If vertices, UVs or targets are not finite, or shapes disagree.
    """
    import pygltflib as g

    if not parts:
        raise WiltfitError("a GLB needs at least one part")
    blob = _Blob()
    meshes, materials, nodes = [], [], []
    images, textures = [], []
    for i, part in enumerate(parts):
        V = _finite(f"{part.name} vertices", np.asarray(part.vertices, dtype=np.float32))
        F = np.asarray(part.faces)
        if V.ndim != 2 or V.shape[1] != 3:
            raise WiltfitError(f"{part.name} vertices must have shape (V, 3); got {V.shape}")
        if F.ndim != 2 or F.shape[1] != 3 or F.shape[0] < 1:
            raise WiltfitError(f"{part.name} faces must have shape (F, 3) with F >= 1; got {F.shape}")
        if F.min() < 0 or F.max() >= len(V):
            raise WiltfitError(f"{part.name} faces index vertices outside 0..{len(V) - 1}")
        attributes = g.Attributes(POSITION=blob.accessor(V, g.VEC3, _ARRAY_BUFFER, minmax=True))
        if part.uv is not None:
            uv = _finite(f"{part.name} uv", np.asarray(part.uv, dtype=np.float32)).copy()
            if uv.shape != (len(V), 2):
                raise WiltfitError(f"{part.name} uv must have shape ({len(V)}, 2); got {uv.shape}")
            uv[:, 1] = 1.0 - uv[:, 1]
            attributes.TEXCOORD_0 = blob.accessor(uv, g.VEC2, _ARRAY_BUFFER)
        indices = blob.accessor(F.astype(np.uint32).reshape(-1), g.SCALAR, _ELEMENT_ARRAY_BUFFER, minmax=True)
        pbr = g.PbrMetallicRoughness(metallicFactor=0.0, roughnessFactor=float(part.roughness))
        if part.texture is not None and part.uv is not None:
            images.append(g.Image(bufferView=blob.view(_png(part.texture), None), mimeType="image/png"))
            textures.append(g.Texture(sampler=0, source=len(images) - 1))
            pbr.baseColorTexture = g.TextureInfo(index=len(textures) - 1)
        else:
            pbr.baseColorFactor = [float(c) for c in part.color]
        materials.append(g.Material(name=part.name, doubleSided=True, pbrMetallicRoughness=pbr))
        primitive = g.Primitive(attributes=attributes, indices=indices, material=len(materials) - 1)
        mesh = g.Mesh(name=part.name, primitives=[primitive])
        if part.targets is not None:
            T = _finite(f"{part.name} targets", np.asarray(part.targets, dtype=np.float32))
            if T.ndim != 3 or T.shape[1:] != V.shape or T.shape[0] < 1:
                raise WiltfitError(f"{part.name} targets must have shape (K, {len(V)}, 3); got {T.shape}")
            primitive.targets = [
                {"POSITION": blob.accessor(t - V, g.VEC3, _ARRAY_BUFFER, minmax=True)} for t in T
            ]
            mesh.weights = [0.0] * len(T)
            if part.target_names is not None:
                mesh.extras = {"targetNames": [str(n) for n in part.target_names]}
        meshes.append(mesh)
        nodes.append(g.Node(name=part.name, mesh=i))
    root = g.Node(name=root_name, children=list(range(1, len(parts) + 1)),
                  rotation=list(ROOT_ROTATION), scale=[ROOT_SCALE] * 3)
    nodes = [root, *nodes]
    animations = []
    if animation is not None:
        part = parts[animation.part]
        K = 0 if part.targets is None else len(part.targets)
        times = _finite("animation times", np.asarray(animation.times, dtype=np.float32))
        if K == 0 or times.shape != (K,) or np.any(np.diff(times) <= 0):
            raise WiltfitError(f"animation times must be ({K},) and strictly increasing; got {times.shape}")
        t_in = blob.accessor(times, g.SCALAR, None, minmax=True)
        w_out = blob.accessor(np.eye(K, dtype=np.float32).reshape(-1), g.SCALAR, None)
        animations.append(g.Animation(
            name=animation.name,
            samplers=[g.AnimationSampler(input=t_in, output=w_out, interpolation="LINEAR")],
            channels=[g.AnimationChannel(
                sampler=0, target=g.AnimationChannelTarget(node=animation.part + 1, path="weights"))],
        ))
    samplers = []
    if textures:
        samplers.append(g.Sampler(magFilter=_LINEAR, minFilter=_LINEAR_MIPMAP_LINEAR,
                                  wrapS=_CLAMP_TO_EDGE, wrapT=_CLAMP_TO_EDGE))
    gltf = g.GLTF2(
        asset=g.Asset(version="2.0", generator="wiltfit"),
        scene=0, scenes=[g.Scene(nodes=[0])], nodes=nodes, meshes=meshes, materials=materials,
        # glTF forbids empty arrays: absent instead
        images=images or None, textures=textures or None, samplers=samplers or None,
        animations=animations or None,
        accessors=blob.accessors, bufferViews=blob.views, buffers=[g.Buffer(byteLength=len(blob.data))],
        extras={"units": "cm, +Z up (the root node converts to glTF's metres, +Y up)", **(extras or {})},
    )
    gltf.set_binary_blob(bytes(blob.data))
    return b"".join(gltf.save_to_bytes())


def write_glb(path: str | os.PathLike, parts: Sequence[Part], **kw) -> Path:
    """Write :func:`glb_bytes` to ``path`` atomically; returns the path."""
    data = glb_bytes(parts, **kw)
    path = Path(path)
    _atomic.write_bytes(path, data)
    return path
