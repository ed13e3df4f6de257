"""Mesh files: PLY, OBJ (+ MTL and texture) and GLB through trimesh, UVs kept, written atomically.

Every file is written to a temporary name in the target folder and renamed into place, so a
reader never sees half a file and a failed export leaves nothing behind.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from . import _atomic
from ._errors import WiltfitError

__all__ = ["save_mesh", "FORMATS"]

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


def save_mesh(mesh, path: str | os.PathLike) -> Path:
    """Write a mesh to PLY, OBJ or GLB, chosen by the file suffix, with its UVs.

    Parameters
    ----------
    mesh : trimesh.Trimesh or LeafModel
        The mesh (a model's flat ``mesh`` if a :class:`wiltfit.LeafModel` is given).
        Coordinates are written as they are (cm, +Z up).
    path : str or path-like
        Target file; ``.ply`` (UVs as vertex ``s, t``), ``.obj`` (with ``<stem>.mtl`` and the
        texture image ``<stem>_texture.png`` beside it, if the mesh has one, so OBJs in one
        folder keep their own textures) or ``.glb`` (UVs and texture embedded).
        The folder must exist.

    Returns
    -------
    Path
        The written file.

    Raises
    ------
    WiltfitError
        If the suffix is not one of the formats, the folder does not exist, or ``mesh`` is not
        a mesh.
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
        _atomic.write_bytes(p, trimesh.exchange.gltf.export_glb(trimesh.Scene(mesh), include_normals=False))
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
