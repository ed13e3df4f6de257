"""Mesh files: PLY, OBJ (+ MTL and texture) and GLB, UVs and texture kept, written atomically.

PLY and OBJ go through trimesh and hold wiltfit's frame (cm, +Z up). GLB goes through the GLB
writer the animations use (``wiltfit._gltf``): the vertex data are cm, +Z up under a root node
that converts them to glTF's frame (metres, +Y up), the texture (a scan) is embedded, materials
are double-sided, and the file passes the Khronos glTF validator.

Every file is written to a temporary name in the target folder and renamed into place, so a
reader never sees half a file and a failed export leaves nothing behind.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from . import _atomic
from ._errors import WiltfitError

__all__ = ["save_mesh", "save_glb", "FORMATS"]

FORMATS = (".ply", ".obj", ".glb")


def _obj_name(stem: str) -> str:
    """``stem`` made safe as an MTL material and texture file name (no spaces)."""
    return re.sub(r"[^\w.-]", "_", stem) or "leaf"


def _named_material(mesh, name: str):
    """A copy of a textured mesh whose material is a ``SimpleMaterial`` called ``name``.

    trimesh's OBJ export names the material, and so the texture image ``<name>.png``, after the
    material (``material_0`` by default), so textured OBJs in one folder would share, and
    overwrite, one texture file.
    """
    from trimesh.visual import TextureVisuals

    mat = mesh.visual.material
    mat = mat.to_simple() if hasattr(mat, "to_simple") else mat.copy()
    mat.name = name
    out = mesh.copy(include_cache=True, include_visual=False)
    out.visual = TextureVisuals(uv=mesh.visual.uv, material=mat)
    return out


def _uv_texture(mesh):
    """A mesh's ``(uv, texture image)``, each ``None`` where it has none."""
    vis = mesh.visual
    uv = getattr(vis, "uv", None) if getattr(vis, "kind", None) == "texture" else None
    if uv is None:
        return None, None
    mat = getattr(vis, "material", None)
    image = getattr(mat, "baseColorTexture", None)  # PBRMaterial
    if image is None:
        image = getattr(mat, "image", None)  # SimpleMaterial
    return np.asarray(uv, dtype=float), image


def _glb(mesh, p: Path) -> None:
    uv, texture = _uv_texture(mesh)
    save_glb(p, mesh.vertices, mesh.faces, uv=uv, texture=texture)


def save_glb(path, vertices, faces, *, uv=None, texture=None) -> Path:
    """Write one leaf mesh given as arrays (cm, +Z up) to GLB as :func:`save_mesh` does, with
    no trimesh: a fit's ``leaf.glb`` from its vertices and its template's faces, UVs and
    texture. Raises :class:`WiltfitError` for a missing folder or arrays of the wrong shape, or
    vertices that are not finite."""
    from ._gltf import Part, write_glb

    p = Path(path)
    if not p.parent.is_dir():
        raise WiltfitError(f"path's folder does not exist: {str(p.parent)!r}")
    part = Part(name=_obj_name(p.stem), vertices=np.asarray(vertices, dtype=float), faces=np.asarray(faces, dtype=np.int64),
                uv=None if uv is None else np.asarray(uv, dtype=float), texture=texture)
    write_glb(p, [part], root_name="leaf")
    return p


def save_mesh(mesh, path: str | os.PathLike) -> Path:
    """Write a mesh to PLY, OBJ or GLB, chosen by the file suffix, with its UVs.

    Parameters
    ----------
    mesh : trimesh.Trimesh or LeafModel
        The mesh (a model's flat ``mesh`` if a :class:`wiltfit.LeafModel` is given), cm, +Z up,
        with its UVs and texture image if it has them.
    path : str or path-like
        Target file; ``.ply`` (UVs as vertex ``s, t``), ``.obj`` (with ``<stem>.mtl`` and the
        texture image ``<stem>_texture.png`` beside it, if the mesh has one, so OBJs in one
        folder keep their own textures), both in cm, +Z up; or ``.glb``: glTF's frame
        (metres, +Y up) through a root node over the cm, +Z-up vertex data, UVs and texture
        embedded, double-sided material. The folder must exist.

    Returns
    -------
    Path
        The written file.

    Raises
    ------
    WiltfitError
        If the suffix is not one of the formats, the folder does not exist, ``mesh`` is not
        a mesh, or (GLB) its vertices are not finite.
    """
    import trimesh

    if hasattr(mesh, "mesh") and not isinstance(mesh, trimesh.Trimesh):
        mesh = mesh.mesh
    if not isinstance(mesh, trimesh.Trimesh):
        raise WiltfitError(f"mesh must be a trimesh.Trimesh or a LeafModel; got {type(mesh).__name__}")
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in FORMATS:
        raise WiltfitError(f"path must end in one of {FORMATS}; got {p.name!r}")
    if not p.parent.is_dir():
        raise WiltfitError(f"path's folder does not exist: {str(p.parent)!r}")
    if suffix == ".ply":
        _atomic.write_bytes(p, trimesh.exchange.ply.export_ply(mesh, encoding="binary"))
    elif suffix == ".glb":
        _glb(mesh, p)
    else:
        from trimesh.exchange.obj import export_obj

        has_tex = getattr(mesh.visual, "kind", None) == "texture" and mesh.visual.uv is not None
        if has_tex:
            text, files = export_obj(
                _named_material(mesh, f"{_obj_name(p.stem)}_texture"),
                include_texture=True, return_texture=True, mtl_name=f"{p.stem}.mtl",
            )
            for name, data in files.items():
                _atomic.write_bytes(p.parent / name, data)
        else:
            text = export_obj(mesh, include_texture=False)
        _atomic.write_bytes(p, text.encode("utf-8"))
    return p
