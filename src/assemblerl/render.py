"""Pictures of furniture and assemblies with matplotlib (no screen needed)."""

from __future__ import annotations

import weakref
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.backend_bases import FigureCanvasBase
from mpl_toolkits.mplot3d.art3d import Poly3DCollection

from assemblerl.files import OutputPathError, atomic_path, check_output_file
from assemblerl.furniture.model import Furniture

PALETTE = plt.get_cmap("tab10").colors + plt.get_cmap("Set2").colors


_SIMPLIFIED: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
"""Per mesh, its simplified (vertices, faces) by face budget: a plan's pictures draw
every part once per step."""


def _simplified(part, max_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """``part``'s mesh with at most ``max_faces`` faces, so big meshes stay light to draw:
    quadric edge-collapse decimation (fast-simplification, the library trimesh's own
    ``simplify_quadric_decimation`` calls; called directly since that wrapper passes it
    the mesh's read-only arrays, which it refuses). A fixed random subset of the faces,
    as before, left holes all over a detailed part (the swivel chair's seat)."""
    mesh = part.mesh
    vertices, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    if len(faces) <= max_faces:
        return vertices, faces
    done = _SIMPLIFIED.setdefault(mesh, {})
    if max_faces not in done:
        import fast_simplification

        points = np.array(vertices, dtype=np.float64)  # writable, C-ordered copies
        triangles = np.array(faces, dtype=np.int64)
        done[max_faces] = fast_simplification.simplify(points, triangles, target_count=max_faces)
    return done[max_faces]


_TAB10, _TAB20 = plt.get_cmap("tab10").colors, plt.get_cmap("tab20").colors
PART_PALETTE = tuple(_TAB10[i] for i in (0, 1, 4, 5, 6, 8, 9)) + tuple(
    _TAB20[i] for i in (1, 3, 9, 11, 13, 17, 19)
)
"""Part colours of the step pictures: tab10 without its green and red (which mark a
correct / wrong step there), then lighter tab20 shades of the same hues."""


def part_color(index: int) -> tuple[float, float, float]:
    """The colour of part ``index`` in every step picture (:data:`PART_PALETTE`)."""
    return PART_PALETTE[index % len(PART_PALETTE)]


def part_triangles(part, max_faces: int = 20000) -> np.ndarray:
    """(F, 3, 3) float triangles of ``part``'s mesh in its own frame (at most
    ``max_faces``: bigger meshes are decimated)."""
    vertices, faces = _simplified(part, max_faces)
    return vertices[faces]


def feature_edges(part, angle_deg: float = 20.0, max_edges: int = 4000) -> np.ndarray:
    """(E, 2, 3) float segments of ``part``'s mesh, in its own frame, where two faces
    meet at more than ``angle_deg`` (the outline of a box, the rims of a cylinder); at
    most ``max_edges``, a fixed subset of more."""
    mesh = part.mesh
    sharp = mesh.face_adjacency_angles > np.deg2rad(angle_deg)
    edges = np.asarray(mesh.face_adjacency_edges)[sharp]
    if len(edges) > max_edges:
        keep = np.random.default_rng(0).choice(len(edges), max_edges, replace=False)
        edges = edges[np.sort(keep)]
    return np.asarray(mesh.vertices)[edges]


def draw_assembly(
    ax,
    furniture: Furniture,
    poses: np.ndarray | None = None,
    parts: list[int] | None = None,
    show_sites: bool = True,
    max_faces: int = 20000,
    highlight: int | None = None,
) -> None:
    """Draw parts (all by default) at ``poses`` (target by default) on a 3-D axis."""
    poses = furniture.target_poses() if poses is None else poses
    chosen = range(furniture.n_parts) if parts is None else parts
    corners = []
    for i in chosen:
        part = furniture.parts[i]
        vertices, faces = _simplified(part, max_faces)
        world = vertices @ poses[i][:3, :3].T + poses[i][:3, 3]
        color = PALETTE[i % len(PALETTE)]
        alpha = 0.9 if highlight in (None, i) else 0.35
        poly = Poly3DCollection(world[faces], facecolor=color, edgecolor="none", alpha=alpha)
        ax.add_collection3d(poly)
        corners.append(world.min(0))
        corners.append(world.max(0))
        if show_sites:
            for site in part.sites:
                p = poses[i] @ site.pose
                marker, size = ("x", 16) if site.is_fake else ("o", 30)
                ax.scatter(
                    *p[:3, 3],
                    color="black" if not site.is_fake else "dimgrey",
                    marker=marker,
                    s=size,
                    depthshade=False,
                )
    lo, hi = np.min(corners, axis=0), np.max(corners, axis=0)
    centre, half = (lo + hi) / 2, (hi - lo).max() / 2 * 1.05
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(centre[2] - half, centre[2] + half)
    ax.set_box_aspect((1, 1, 1))
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")


def picture_format(out: str | Path) -> str:
    """The matplotlib format of a picture file, from its suffix (``png`` without one).

    :raises OutputPathError: for a suffix matplotlib cannot write, or an ``out`` that is
        an existing folder or below a file (see
        :func:`~assemblerl.files.check_output_file`).
    """
    out = check_output_file(out)
    fmt = out.suffix[1:].lower() or "png"
    supported = FigureCanvasBase.get_supported_filetypes()
    if fmt not in supported:
        raise OutputPathError(
            out,
            f"cannot write pictures of type {out.suffix!r}; use one of "
            + ", ".join(f".{k}" for k in sorted(supported)),
        )
    return fmt


def _draw_furniture(fig: plt.Figure, furniture: Furniture, show_sites: bool) -> None:
    ax = fig.add_subplot(111, projection="3d")
    draw_assembly(ax, furniture, show_sites=show_sites)
    ax.view_init(elev=22, azim=-60)
    handles = [
        plt.Line2D(
            [],
            [],
            color=PALETTE[i % len(PALETTE)],
            lw=8,
            label=p.name + ("  (seed)" if i == furniture.seed else ""),
        )
        for i, p in enumerate(furniture.parts)
    ]
    if show_sites:
        handles.append(plt.Line2D([], [], color="black", marker="o", ls="", label="real site"))
        handles.append(plt.Line2D([], [], color="grey", marker="x", ls="", label="distractor site"))
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8)
    ax.set_title(
        f"{furniture.name}: {furniture.n_parts} parts, {furniture.sites_per_part} sites each"
    )
    fig.tight_layout()


def render_furniture(furniture: Furniture, out: str | Path, show_sites: bool = True) -> Path:
    """Save a picture of the assembled furniture: parts coloured, sites marked
    (dots: real sites, crosses: distractors), the seed named in the legend.

    The format follows ``out``'s suffix (PNG without one); the file is written to a
    temporary file in the same folder, then renamed.

    :raises OutputPathError: for an unsupported suffix or an ``out`` that is a folder or
        below a file, before anything is drawn.
    """
    out = Path(out)
    fmt = picture_format(out)
    fig = plt.figure(figsize=(9, 7), dpi=110)
    try:
        _draw_furniture(fig, furniture, show_sites)
        with atomic_path(out) as tmp:
            fig.savefig(tmp, format=fmt)
    finally:
        plt.close(fig)
    return out


def assembly_frame(
    furniture: Furniture,
    poses: np.ndarray,
    parts: list[int],
    size: int = 480,
    title: str = "",
) -> np.ndarray:
    """(size, size, 3) uint8 picture of ``parts`` at ``poses``, the env's ``rgb_array``
    frame. The view is fixed by the assembled furniture's extent (plus a margin for the
    seed's scattered start), so that the frames of an episode line up in a video."""
    fig = plt.figure(figsize=(size / 100, size / 100), dpi=100)
    try:
        ax = fig.add_subplot(111, projection="3d")
        draw_assembly(ax, furniture, poses, parts, show_sites=False, max_faces=4000)
        target = furniture.target_poses()
        corners = np.concatenate(
            [
                p.mesh.vertices @ t[:3, :3].T + t[:3, 3]
                for p, t in zip(furniture.parts, target, strict=True)
            ]
        )
        lo, hi = corners.min(0), corners.max(0)
        centre, half = (lo + hi) / 2, (hi - lo).max() / 2 * 1.4
        for axis, c in zip("xyz", centre, strict=True):
            getattr(ax, f"set_{axis}lim")(c - half, c + half)
        ax.view_init(elev=22, azim=-60)
        if title:
            ax.set_title(title, fontsize=9)
        fig.canvas.draw()
        return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    finally:
        plt.close(fig)
