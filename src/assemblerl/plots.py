"""Pictures of an assembly plan and of a training run (matplotlib, no screen needed).

* :func:`plot_assembly_steps`: one picture per step of the growing assembly (as the
  paper's Fig. 7), :func:`plot_contact_sheet`: all of them in one image;
* :func:`plot_measures`: the reward and the two measures per step (as Fig. 4);
* :func:`plot_training`: the periodic evaluations of ``metrics.csv``.

The assembly is drawn from the plan's relative poses with the seed at
``plan.display_pose`` (its target pose up to a symmetry), so it grows where the target
furniture stands; each part keeps its colour (:func:`assemblerl.render.part_color`) in
every picture. Every file is written atomically (temporary file, then replace).
"""

from __future__ import annotations

import textwrap
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.lines import Line2D
from matplotlib.patches import Patch
from matplotlib.ticker import MaxNLocator
from mpl_toolkits.mplot3d import proj3d
from mpl_toolkits.mplot3d.art3d import Line3DCollection, Poly3DCollection

from assemblerl.files import atomic_path
from assemblerl.furniture.model import Furniture
from assemblerl.plan import AssemblyPlan, PlanStep
from assemblerl.render import feature_edges, part_color, part_triangles

GOOD, BAD, NEUTRAL = "#2a9d4b", "#d62728", "#7f7f7f"
GHOST, FLOOR = "#b0b0b0", "#f1f1ec"
LIGHT_DIR = np.array([-0.35, -0.55, 0.76]) / np.linalg.norm([-0.35, -0.55, 0.76])


@dataclass(frozen=True)
class StepStyle:
    """How the step pictures look."""

    elev: float = 18.0
    azim: float = -58.0
    dpi: int = 90
    size: tuple[float, float] = (8.0, 5.6)
    max_faces: int = 4000
    ghost: bool = True
    """Draw the target places not yet filled as light grey ghosts."""


def _save(fig: plt.Figure, out: str | Path, dpi: int) -> Path:
    out = Path(out)
    try:
        with atomic_path(out) as tmp:
            fig.savefig(tmp, dpi=dpi, format="png")
    finally:
        plt.close(fig)
    return out


# --------------------------------------------------------------------------- steps


def _apply(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ pose[:3, :3].T + pose[:3, 3]


def _short_site(name: str) -> str:
    """``"seat-leg,0,90,conn_site4_fake1"`` -> ``"conn_site4_fake1"``."""
    return name.split(",")[-1].strip()


def _subdivide(tri: np.ndarray, max_edge: float, max_faces: int) -> np.ndarray:
    """(F, 3, 3) triangles split at their edge midpoints until no edge is longer than
    ``max_edge`` (or there would be more than ``max_faces``): small triangles let
    matplotlib's per-polygon depth sort paint a big plate and the legs under it right."""
    for _ in range(8):
        length = np.max(np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2), axis=1)
        big = length > max_edge
        if not big.any() or len(tri) + 3 * int(big.sum()) > max_faces:
            break
        a, b, c = tri[big, 0], tri[big, 1], tri[big, 2]
        ab, bc, ca = (a + b) / 2, (b + c) / 2, (c + a) / 2
        split = np.stack(
            [np.stack(t, axis=1) for t in ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))]
        ).reshape(-1, 3, 3)
        tri = np.concatenate([tri[~big], split])
    return tri


class _Scene:
    """Geometry of one furniture and one plan, shared by every step picture."""

    def __init__(self, furniture: Furniture, plan: AssemblyPlan, style: StepStyle) -> None:
        if tuple(furniture.part_names) != tuple(plan.part_names):
            raise ValueError(
                f"plan of {plan.furniture} ({list(plan.part_names)}) does not match "
                f"furniture {furniture.name} ({furniture.part_names})"
            )
        self.furniture, self.plan, self.style = furniture, plan, style
        self.targets = furniture.target_poses()
        self.display = np.asarray(plan.display_pose)
        raw = [part_triangles(p, style.max_faces) for p in furniture.parts]
        everything = np.concatenate(
            [_apply(t, r.reshape(-1, 3)) for t, r in zip(self.targets, raw, strict=True)]
        )
        size = float(np.ptp(everything, axis=0).max())
        self.floor_z = float(everything[:, 2].min())
        self.raw = raw
        self.triangles = [_subdivide(r, 0.06 * size, style.max_faces) for r in raw]
        self.edges = [feature_edges(p, angle_deg=35.0) for p in furniture.parts]
        self.centres = [np.asarray(p.mesh.vertices).mean(axis=0) for p in furniture.parts]
        self.diagonals = [float(np.linalg.norm(p.extents)) for p in furniture.parts]
        final = self.placed(len(plan.steps))
        points = np.concatenate(
            [everything] + [_apply(pose, raw[i].reshape(-1, 3)) for i, pose in final.items()]
        )
        lo, hi = points.min(axis=0), points.max(axis=0)
        pad = 0.03 * (hi - lo).max()
        self.centre, self.half = (lo + hi) / 2, (hi - lo) / 2 + pad

    def placed(self, upto: int) -> dict[int, np.ndarray]:
        """World poses (for the picture) of the parts assembled after step ``upto``."""
        return {i: self.display @ rel for i, rel in self.plan.relative_poses(upto).items()}

    def empty_slots(self, placed: dict[int, np.ndarray]) -> list[int]:
        """Target places that no assembled part occupies (centres within 5 % of the
        part's diagonal)."""
        drawn = [_apply(pose, self.centres[i][None])[0] for i, pose in placed.items()]
        empty = []
        for q in range(self.furniture.n_parts):
            centre = _apply(self.targets[q], self.centres[q][None])[0]
            tol = 0.05 * self.diagonals[q]
            if not any(np.linalg.norm(centre - c) < tol for c in drawn):
                empty.append(q)
        return empty

    def _faces(self, i: int, pose: np.ndarray, alpha: float, colour=None) -> tuple:
        """Triangles (F, 3, 3) of part ``i`` at ``pose`` and their (F, 4) colours,
        flat-shaded with two-sided light (the winding of the triangles does not matter)."""
        tri = _apply(pose, self.triangles[i].reshape(-1, 3)).reshape(-1, 3, 3)
        normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        light = 0.45 + 0.55 * np.abs(normals @ LIGHT_DIR)
        base = np.asarray(matplotlib.colors.to_rgb(colour or part_color(i)))
        colours = np.column_stack([np.clip(light[:, None] * base, 0, 1), np.full(len(tri), alpha)])
        return tri, colours

    def _segments(self, i: int, pose: np.ndarray) -> np.ndarray:
        return _apply(pose, self.edges[i].reshape(-1, 3)).reshape(-1, 2, 3)

    def draw(self, ax, upto: int, compact: bool = False) -> None:
        """Draw the assembly after step ``upto`` (0: the seed alone) on a 3-D axis: a
        light floor under the target furniture, the empty target places as ghosts, the
        assembled parts opaque and, for an attaching step, the new part outlined (green:
        correct, red: wrong; drawn on top, so it shows through) with a star at the
        joined sites."""
        step = self.plan.steps[upto - 1] if upto > 0 else None
        new = step.part if step is not None and step.attached else None
        placed = self.placed(upto)
        ax.computed_zorder = False  # floor, then the depth-sorted faces, then highlights
        lo, hi = self.centre - self.half, self.centre + self.half
        z = self.floor_z
        corners = [(lo[0], lo[1], z), (hi[0], lo[1], z), (hi[0], hi[1], z), (lo[0], hi[1], z)]
        ax.add_collection3d(
            Poly3DCollection([corners], facecolors=FLOOR, edgecolors="#d0d0d0", zorder=0)
        )
        tris, colours = [], []
        for q in self.empty_slots(placed) if self.style.ghost else []:
            ax.add_collection3d(
                Line3DCollection(
                    self._segments(q, self.targets[q]),
                    colors="#a8a8a8",
                    linewidths=0.7,
                    linestyles="--",
                    zorder=1,
                )
            )
            # behind the parts, unshaded and unsplit: faint however many faces overlap
            ghost = _apply(self.targets[q], self.raw[q].reshape(-1, 3)).reshape(-1, 3, 3)
            ax.add_collection3d(
                Poly3DCollection(ghost, facecolors=GHOST, edgecolors="none", alpha=0.12, zorder=1)
            )
        for i, pose in placed.items():
            tri, col = self._faces(i, pose, 1.0)
            tris.append(tri)
            colours.append(col)
        ax.add_collection3d(
            # edges in the face colour hide the antialiasing seams between triangles
            Poly3DCollection(
                np.concatenate(tris),
                facecolors=np.concatenate(colours),
                edgecolors=np.concatenate(colours),
                linewidths=0.3,
                zorder=2,
            )
        )
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_zlim(lo[2], hi[2])
        ax.set_box_aspect(tuple(hi - lo), zoom=1.15 if compact else 1.0)
        ax.view_init(elev=self.style.elev, azim=self.style.azim)
        ax.set_proj_type("ortho")  # equal parts look equal wherever they stand
        ax.set_axis_off()
        if new is None:
            return
        colour = GOOD if step.correct else BAD
        ax.add_collection3d(
            Line3DCollection(
                self._segments(new, placed[new]),
                colors=colour,
                linewidths=1.2 if compact else 1.6,
                zorder=3,
            )
        )
        joint = (placed[new] @ self.furniture.parts[new].sites[step.site].pose)[:3, 3]
        ax.plot(
            *[[v] for v in joint],
            marker="*",
            ms=9 if compact else 14,
            color="black",
            mec="white",
            mew=0.8,
            ls="",
            zorder=4,
        )
        if not compact:
            self._label(ax, joint, f"{step.part_name} joined here", colour)

    def _label(self, ax, point: np.ndarray, text: str, colour: str) -> None:
        """A 2-D label with an arrow to a 3-D point, beside it on the side away from
        the scene centre."""
        proj = ax.get_proj()
        x, y, _ = proj3d.proj_transform(*point, proj)
        cx, _, _ = proj3d.proj_transform(*self.centre, proj)
        ax.annotate(
            text,
            xy=(x, y),
            xytext=(45.0 if x >= cx else -45.0, 40.0),
            textcoords="offset points",
            ha="center",
            va="center",
            fontsize=9,
            color=colour,
            bbox={"boxstyle": "round,pad=0.25", "fc": "white", "ec": colour, "alpha": 0.9},
            arrowprops={"arrowstyle": "->", "color": colour, "lw": 1.2},
            zorder=5,
        )

    def legend_handles(self, upto: int) -> list:
        attached_at = {s.part: s.step for s in self.plan.steps[:upto] if s.attached}
        handles = []
        for i, name in enumerate(self.plan.part_names):
            if i == self.plan.seed:
                label = f"{name} (seed)"
            elif i in attached_at:
                label = f"{name} (step {attached_at[i]})"
            else:
                label = f"{name} (not yet)"
            handles.append(Patch(facecolor=part_color(i), edgecolor="none", label=label))
        handles += [
            Line2D([], [], color=GOOD, lw=2.2, label="just attached, correct"),
            Line2D([], [], color=BAD, lw=2.2, label="just attached, wrong"),
            Line2D(
                [], [], color="black", marker="*", ls="", ms=10, label="new joint (sites joined)"
            ),
        ]
        if self.style.ghost:
            handles.append(
                Patch(
                    facecolor=GHOST,
                    edgecolor=GHOST,
                    ls="--",
                    alpha=0.4,
                    label="target place, empty",
                )
            )
        return handles


def step_caption(step: PlanStep | None, plan: AssemblyPlan) -> tuple[str, str, str]:
    """(headline, sites line, result line) describing ``step`` (None: the start)."""
    total = len(plan.steps)
    if step is None:
        return (
            f"Start: the seed part {plan.seed_name} alone",
            f"{plan.furniture}, {len(plan.part_names)} parts; the episode has {total} steps",
            f"incompleteness {100 * plan.initial_incompleteness:.1f} cm, "
            f"incorrectness {plan.initial_incorrectness} points",
        )
    sites = (
        f"site {_short_site(step.site_name)} ({_kind(step.site_real)}) of {step.part_name} to "
        f"site {_short_site(step.onto_site_name)} ({_kind(step.onto_site_real)}) of "
        f"{step.onto_name}"
    )
    if step.attached:
        head = f"Step {step.step}/{total}: attach {step.part_name} to {step.onto_name}"
        verdict = "correct" if step.correct else "WRONG"
        result = (
            f"reward {step.reward:+.1f}, ground truth: {verdict}; "
            f"incorrectness {step.incorrectness} pts, incompleteness "
            f"{100 * step.incompleteness:.1f} cm"
        )
    else:
        head = f"Step {step.step}/{total}: invalid action ({step.outcome.replace('_', ' ')})"
        result = f"reward {step.reward:+.1f}; nothing changes"
    return head, sites, result


def _kind(real: bool) -> str:
    return "real" if real else "distractor"


def _caption_colour(step: PlanStep | None) -> str:
    if step is None:
        return "black"
    if not step.attached:
        return NEUTRAL
    return GOOD if step.correct else BAD


def plot_assembly_steps(
    furniture: Furniture,
    plan: AssemblyPlan,
    out_dir: str | Path,
    style: StepStyle = StepStyle(),
) -> list[Path]:
    """Write ``step_00.png`` (the seed alone) and ``step_<k>.png`` for every step of
    ``plan`` into ``out_dir``; returns their paths in order."""
    scene = _Scene(furniture, plan, style)
    out_dir = Path(out_dir)
    paths = []
    for upto in range(len(plan.steps) + 1):
        step = plan.steps[upto - 1] if upto else None
        fig = plt.figure(figsize=style.size)
        ax = fig.add_axes((0.0, 0.0, 0.66, 0.84), projection="3d")
        scene.draw(ax, upto)
        head, sites, result = step_caption(step, plan)
        fig.text(0.02, 0.965, head, fontsize=12, weight="bold", va="top")
        fig.text(0.02, 0.915, sites, fontsize=8.5, va="top")
        fig.text(0.02, 0.875, result, fontsize=9.5, va="top", color=_caption_colour(step))
        fig.legend(
            handles=scene.legend_handles(upto),
            loc="center left",
            bbox_to_anchor=(0.66, 0.45),
            fontsize=8.5,
            frameon=False,
        )
        paths.append(_save(fig, out_dir / f"step_{upto:02d}.png", style.dpi))
    return paths


def plot_contact_sheet(
    furniture: Furniture,
    plan: AssemblyPlan,
    out: str | Path,
    style: StepStyle = StepStyle(),
    columns: int = 4,
) -> Path:
    """All steps of ``plan`` (and the start) in one image, left to right, top to bottom."""
    scene = _Scene(furniture, plan, style)
    count = len(plan.steps) + 1
    rows = -(-count // columns)
    cols = -(-count // rows)
    fig = plt.figure(figsize=(2.8 * cols + 2.3, 2.5 * rows + 0.9))
    fig.subplots_adjust(  # room for the two-line step captions under the title
        left=0.0,
        right=1 - 2.3 / fig.get_figwidth(),
        bottom=0.0,
        top=1 - 0.75 / fig.get_figheight(),
        wspace=0.0,
        hspace=0.15,
    )
    for upto in range(count):
        ax = fig.add_subplot(rows, cols, upto + 1, projection="3d")
        scene.draw(ax, upto, compact=True)
        step = plan.steps[upto - 1] if upto else None
        if step is None:
            label = f"start: {plan.seed_name}"
        elif step.attached:
            verdict = "correct" if step.correct else "wrong"
            joined = textwrap.fill(f"{step.step}: {step.part_name} -> {step.onto_name}", 34)
            label = f"{joined}\n{step.reward:+.0f}, {verdict}"  # a long line ran into the next
        else:
            label = f"{step.step}: invalid action, {step.reward:+.0f}"
        ax.set_title(label, fontsize=9, color=_caption_colour(step), pad=0)
    verdict = "assembled correctly" if plan.sr_a else "not assembled correctly"
    fig.suptitle(
        f"{plan.furniture}: {verdict} (SR_con {plan.sr_con:.2f}, total reward "
        f"{plan.total_reward:+.1f})",
        fontsize=11,
        weight="bold",
    )
    fig.legend(
        handles=scene.legend_handles(len(plan.steps)),
        loc="center right",
        fontsize=8,
        frameon=False,
    )
    return _save(fig, out, style.dpi)


# --------------------------------------------------------------------------- measures


def plot_measures(plan: AssemblyPlan, out: str | Path, dpi: int = 90) -> Path:
    """Reward, incompleteness and incorrectness per step of ``plan`` (paper Fig. 4)."""
    steps = plan.steps
    x = np.arange(len(steps) + 1)
    incompleteness = [plan.initial_incompleteness] + [s.incompleteness for s in steps]
    incorrectness = [plan.initial_incorrectness] + [s.incorrectness for s in steps]
    colours = [_caption_colour(s) for s in steps]
    paper = plan.reward == "assemblerl"  # Alg. 1's rules, worth spelling out on the axes
    fig, (ax_r, ax_c, ax_i) = plt.subplots(3, 1, figsize=(7.5, 7.2), sharex=True)
    bars = ax_r.bar(x[1:], [s.reward for s in steps], color=colours, width=0.6)
    for bar, s in zip(bars, steps, strict=True):
        height = s.reward
        ax_r.annotate(
            f"{height:+.0f}",
            (bar.get_x() + bar.get_width() / 2, height),
            xytext=(0, 3 if height >= 0 else -3),
            textcoords="offset points",
            ha="center",
            va="bottom" if height >= 0 else "top",
            fontsize=8,
        )
    ax_r.axhline(0, color="black", lw=0.6)
    low, high = min([0.0, *[s.reward for s in steps]]), max([0.0, *[s.reward for s in steps]])
    pad = 0.25 * max(high - low, 1.0)
    ax_r.set_ylim(low - pad, high + pad)
    ax_r.set_ylabel("reward")
    ax_r.legend(
        handles=[
            Patch(color=GOOD, label="attached, correct (ground truth)"),
            Patch(color=BAD, label="attached, wrong"),
            Patch(color=NEUTRAL, label="invalid action"),
        ],
        fontsize=8,
        loc="lower center",
        bbox_to_anchor=(0.5, 1.0),
        ncols=3,
        frameon=False,
    )
    ax_c.plot(x, 100 * np.asarray(incompleteness), "o-", color="#1f77b4")
    ax_c.set_ylabel("incompleteness (cm)\nmean dist. $P^T \\to P^t$")
    if paper:
        ax_c.plot([], [], " ", label="Alg. 1: reward -10 and episode ends if it does not drop")
        ax_c.legend(fontsize=8, loc="upper right", frameon=False, handlelength=0)
    ax_c.set_ylim(0, 1.2 * max(incompleteness) * 100)
    ax_i.plot(x, incorrectness, "s-", color="#ff7f0e")
    ax_i.axhline(
        plan.n_th,
        color=BAD,
        ls="--",
        lw=1,
        label=f"threshold $n_{{th}}$ = {plan.n_th} points"
        + (": reward +5 at or below, -5 above" if paper else ""),
    )
    ax_i.legend(fontsize=8, loc="upper left", frameon=False)
    ax_i.set_ylabel(f"incorrectness (points)\n> {100 * plan.d_th:.1f} cm from $P^T$")
    ax_i.set_ylim(0, 1.25 * max(plan.n_th, *incorrectness, 1))
    labels = ["start"] + [
        f"{s.step}\n{s.part_name}" if s.attached else f"{s.step}\ninvalid" for s in steps
    ]
    ax_i.set_xticks(x, labels, fontsize=8)
    ax_i.set_xlabel("step (part attached)")
    for ax in (ax_r, ax_c, ax_i):
        ax.grid(alpha=0.3)
        ax.set_xlim(-0.5, len(steps) + 0.5)
    verdict = "correct assembly" if plan.sr_a else "incorrect assembly"
    fig.suptitle(
        f"{plan.furniture}, reward '{plan.reward}': {verdict}\n"
        f"total reward {plan.total_reward:+.1f}, SR_con {plan.sr_con:.2f} "
        f"(labels {plan.label_sr_con:.2f}), ended: {plan.ended_by}",
        fontsize=10,
    )
    fig.tight_layout()
    return _save(fig, out, dpi)


# --------------------------------------------------------------------------- training


def _time_unit(seconds: float) -> tuple[float, str]:
    if seconds < 120:
        return 1.0, "s"
    if seconds < 7200:
        return 60.0, "min"
    return 3600.0, "h"


def plot_training(
    rows: Sequence[dict[str, float]], out: str | Path, title: str = "", dpi: int = 90
) -> Path:
    """Episode reward, SR_con and SR_a of the periodic deterministic evaluations
    (``metrics.csv`` rows, see :func:`assemblerl.training.read_metrics`) against
    environment steps, wall-clock time on the top axis."""
    fig, (ax_r, ax_s) = plt.subplots(2, 1, figsize=(7.5, 6.0), sharex=True)
    if not rows:
        for ax in (ax_r, ax_s):
            ax.set_axis_off()
        fig.text(
            0.5,
            0.5,
            "no evaluations yet (metrics.csv is missing or empty)",
            ha="center",
            va="center",
            fontsize=12,
        )
        fig.suptitle(title or "training curves")
        return _save(fig, out, dpi)
    steps = np.array([r["timesteps"] for r in rows], dtype=float)
    seconds = np.array([r.get("wall_time", np.nan) for r in rows], dtype=float)
    ax_r.plot(steps, [r["episode_reward"] for r in rows], "o-", ms=3, color="#1f77b4")
    ax_r.set_ylabel("episode reward\n(deterministic evaluation)")
    ax_s.plot(steps, [r["sr_con"] for r in rows], "o-", ms=3, label="SR_con", color="#2ca02c")
    ax_s.plot(steps, [r["sr_a"] for r in rows], "s--", ms=3, label="SR_a", color="#d62728")
    if all("label_sr_con" in r for r in rows):
        ax_s.plot(
            steps, [r["label_sr_con"] for r in rows], ":", label="SR_con (labels)", color="#9467bd"
        )
    ax_s.set_ylim(-0.05, 1.05)
    ax_s.set_ylabel("success rate")
    ax_s.set_xlabel("environment steps")
    ax_s.legend(fontsize=8, loc="lower center", bbox_to_anchor=(0.5, 1.0), ncols=3, frameon=False)
    for ax in (ax_r, ax_s):
        ax.grid(alpha=0.3)
    total = ""
    if np.isfinite(seconds).all():
        scale, unit = _time_unit(float(seconds[-1]))
        total = f", {seconds[-1] / scale:.1f} {unit} wall-clock"
        if len(steps) > 1 and np.all(np.diff(steps) > 0) and np.all(np.diff(seconds) > 0):
            clock = seconds / scale
            top = ax_r.secondary_xaxis(
                "top",
                functions=(
                    lambda s: np.interp(s, steps, clock),
                    lambda c: np.interp(c, clock, steps),
                ),
            )
            ticks = MaxNLocator(6).tick_values(clock[0], clock[-1])
            top.set_xticks([t for t in ticks if clock[0] <= t <= clock[-1]])
            top.set_xlabel(f"wall-clock ({unit})")
    fig.suptitle(f"{title or 'training'}: {int(steps[-1])} steps{total}", fontsize=11)
    fig.tight_layout()
    return _save(fig, out, dpi)
