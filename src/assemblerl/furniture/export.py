"""Writer for the IKEA Furniture Assembly Environment format (MuJoCo MJCF XML + STL).

:func:`export_mjcf` is the inverse of :func:`~assemblerl.furniture.mjcf.load_mjcf`: reading
the written file back (with the same ``sites_per_part``) gives the same parts in the same
order, the same sites (names, order, fake flags), the same meshes when their vertices are
float32-representable (binary STL stores float32) and already merged as trimesh merges an
STL on loading, and the same poses up to the quaternion round trip (about 1e-16). The seed
part is not stored: the loader picks the largest part by area, which is the default seed.
"""

from __future__ import annotations

import os
import re
import shutil
import tempfile
from collections.abc import Iterable
from pathlib import Path
from xml.etree import ElementTree as ET

import numpy as np

from assemblerl.files import (
    OutputPathError,
    check_output_file,
    check_output_folder,
    folders_to_make,
    remove_folders,
)
from assemblerl.furniture.model import Furniture
from assemblerl.geometry.transforms import matrix_to_quat_wxyz

_UNSAFE = re.compile(r"[^A-Za-z0-9_.-]+")
EXPORT_MARK = "written by assemblerl export"
"""The comment that opens every exported XML: only a file with it is replaced."""
_REAL_RGBA = "0.9019 0.0980 0.2941 0.3"
_FAKE_RGBA = "0.2 0.2 0.9 0.3"


def _safe(name: str) -> str:
    """A file-name-safe version of ``name`` (never empty, never hidden)."""
    cleaned = _UNSAFE.sub("_", name).lstrip(".")
    return cleaned or "unnamed"


def _numbers(values: Iterable[float]) -> str:
    """Space-separated shortest exact (``repr``) decimals."""
    return " ".join(repr(float(v)) for v in values)


def _pose_attrs(pose: np.ndarray) -> dict[str, str]:
    return {"pos": _numbers(pose[:3, 3]), "quat": _numbers(matrix_to_quat_wxyz(pose[:3, :3]))}


def mesh_file_names(furniture: Furniture) -> list[str]:
    """One distinct ``.stl`` file name per part (unique even on case-insensitive disks)."""
    names, taken = [], set()
    for part in furniture.parts:
        stem, k = _safe(part.name), 1
        name = f"{stem}.stl"
        while name.lower() in taken:
            k += 1
            name = f"{stem}_{k}.stl"
        taken.add(name.lower())
        names.append(name)
    return names


def mjcf_tree(furniture: Furniture, mesh_dir: str, files: list[str]) -> ET.ElementTree:
    """The XML document, with mesh files at ``<mesh_dir>/<file>`` relative to the XML."""
    root = ET.Element("mujoco", model=furniture.name)
    root.append(ET.Comment(f" {EXPORT_MARK} "))
    asset = ET.SubElement(root, "asset")
    for part, file in zip(furniture.parts, files, strict=True):
        ET.SubElement(asset, "mesh", name=part.name, file=f"{mesh_dir}/{file}", scale="1 1 1")
    world = ET.SubElement(root, "worldbody")
    for part in furniture.parts:
        body = ET.SubElement(world, "body", name=part.name, **_pose_attrs(part.target_pose))
        ET.SubElement(
            body, "geom", name=f"{part.name}_geom", type="mesh", mesh=part.name, pos="0 0 0"
        )
        for site in part.sites:
            rgba = _FAKE_RGBA if site.is_fake else _REAL_RGBA
            ET.SubElement(
                body, "site", name=site.name, **_pose_attrs(site.pose), size="0.01", rgba=rgba
            )
    tree = ET.ElementTree(root)
    ET.indent(tree)
    return tree


def _check_replaceable(out_dir: Path, stem: str) -> None:
    """:class:`OutputPathError` when ``<stem>.xml`` or the mesh folder ``<stem>/`` exists
    in ``out_dir`` and is not an earlier export: an original file (the very file the
    furniture was read from, say, when ``out_dir`` is its library) and its meshes would be
    replaced by the export, which has other mesh files and generated distractor sites."""
    xml, meshes = out_dir / f"{stem}.xml", out_dir / stem
    if xml.is_file():
        with xml.open("rb") as f:
            exported = EXPORT_MARK.encode() in f.read(4096)
        if not exported:
            raise OutputPathError(
                xml,
                "exists and was not written by assemblerl export; exporting would replace "
                f"it and its mesh folder {stem}/: export to another folder or move it away",
            )
    elif meshes.exists() or meshes.is_symlink():
        raise OutputPathError(
            meshes,
            f"exists without an exported {stem}.xml beside it; exporting would replace it: "
            "export to another folder or move it away",
        )


def _install(staging: Path, out_dir: Path, stem: str) -> None:
    """Move the staged mesh folder then the XML into place (each by an atomic rename)."""
    target = out_dir / stem
    if target.exists() or target.is_symlink():
        os.replace(target, staging / "previous")  # removed with the staging folder
    os.replace(staging / "meshes", target)
    os.replace(staging / "model.xml", out_dir / f"{stem}.xml")


def export_mjcf(furniture: Furniture, out_dir: str | Path) -> Path:
    """Write ``<out_dir>/<name>.xml`` and its meshes ``<out_dir>/<name>/<part>.stl``.

    Everything is first written to a hidden temporary folder inside ``out_dir`` and then
    renamed into place, replacing an earlier export of the same name (an XML that opens
    with :data:`EXPORT_MARK`), never another file; on error nothing is left behind. File
    names are ``name`` with characters outside ``[A-Za-z0-9_.-]`` replaced by ``_`` (the
    XML keeps the exact names).

    :returns: the path of the XML file.
    :raises OutputPathError: if ``out_dir`` is a file (or below one), or
        ``<out_dir>/<name>.xml`` is a folder, or it or the mesh folder ``<out_dir>/<name>``
        exists and is not an earlier export; checked before anything is written.
    """
    out_dir = check_output_folder(out_dir)
    stem = _safe(furniture.name)
    check_output_file(out_dir / f"{stem}.xml")
    _check_replaceable(out_dir, stem)
    made = folders_to_make(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    files = mesh_file_names(furniture)
    installed = False
    try:
        staging = Path(tempfile.mkdtemp(prefix=f".{stem}.", suffix=".tmp", dir=out_dir))
        try:
            (staging / "meshes").mkdir()
            for part, file in zip(furniture.parts, files, strict=True):
                part.mesh.export(staging / "meshes" / file, file_type="stl")
            tree = mjcf_tree(furniture, stem, files)
            tree.write(staging / "model.xml", encoding="utf-8", xml_declaration=True)
            _install(staging, out_dir, stem)
            installed = True
        finally:
            shutil.rmtree(staging, ignore_errors=True)
    finally:
        if not installed:  # the folders this call made, if they are empty again
            remove_folders(made)
    return out_dir / f"{stem}.xml"
