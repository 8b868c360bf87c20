"""Assembly plans: one episode of a policy written down step by step (paper Fig. 4, 7).

:func:`make_plan` plays one episode and records, for every action, which part was joined
to which through which sites, what the action did, its reward with its named terms, the
two measures of the partial assembly after it (incompleteness, incorrectness), the
ground-truth verdict (never seen by the policy) and where the attached part ended up,
relative to the seed part and in the world. A plan is plain data: :func:`write_plan`
saves it as JSON (atomically), :func:`load_plan` reads it back.

Frames: ``relative_pose`` maps the attached part's frame to the seed part's frame (as
:meth:`~assemblerl.assembly.state.AssemblyState.relative_poses`, from the site frames of
the connections alone); ``world_pose`` is its pose in the env's world after the step.
``AssemblyPlan.display_pose`` is the world pose at which to draw the seed so that the
assembly sits where the target furniture stands: the seed's target pose, turned by the
symmetry of the seed that best matches what was built (a table top that the policy
turned over still shows its legs pointing down).
"""

from __future__ import annotations

import json
import types
import typing
from collections.abc import Callable
from dataclasses import MISSING, asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from assemblerl.assembly.actions import decode
from assemblerl.assembly.state import AssemblyState
from assemblerl.env.assembly_env import AssemblyEnv
from assemblerl.errors import AssemblerlError
from assemblerl.evaluation import Policy, run_episode
from assemblerl.furniture.model import Furniture
from assemblerl.groundtruth import GroundTruth

PLAN_VERSION = 1
ATTACHED = "attached"


class PlanFormatError(AssemblerlError, ValueError):
    """A plan file that cannot be read (missing, not JSON, or missing fields)."""


@dataclass(frozen=True, eq=False)
class PlanStep:
    """One action of an episode and what it did.

    ``part`` is the part the action moves into the assembly, ``onto`` the assembled
    part it is joined to (for an invalid action: the part outside / inside the
    assembly when there is one of each, else the action's second and first part,
    ``j`` and ``i``, as for an attaching action whose ``j`` is outside).
    Sites are indices into the part's sites; ``*_real`` is False for distractors.
    Measures are those of the partial assembly after the step (an invalid action
    leaves them unchanged). ``correct`` (geometric ground truth of the attached part),
    ``label_correct`` (site labels match), ``slot`` (the target part whose place it
    took) and the poses are None unless the part was attached.

    :param relative_pose: (4, 4) pose of ``part`` in the seed part's frame.
    :param world_pose: (4, 4) pose of ``part`` in the env's world after the step.
    """

    step: int
    action: int
    outcome: str
    part: int
    part_name: str
    site: int
    site_name: str
    site_real: bool
    onto: int
    onto_name: str
    onto_site: int
    onto_site_name: str
    onto_site_real: bool
    reward: float
    reward_terms: dict[str, float]
    incompleteness: float
    incorrectness: int
    chamfer: float
    n_assembled: int
    sr_con: float
    sr_a: bool
    label_sr_con: float
    correct: bool | None = None
    label_correct: bool | None = None
    slot: int | None = None
    slot_name: str | None = None
    placement_error: float | None = None
    relative_pose: np.ndarray | None = None
    world_pose: np.ndarray | None = None

    @property
    def attached(self) -> bool:
        return self.outcome == ATTACHED

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        for key in ("relative_pose", "world_pose"):
            value = getattr(self, key)
            out[key] = None if value is None else np.asarray(value).tolist()
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PlanStep:
        if not isinstance(data, dict):
            raise PlanFormatError(f"a step is a JSON object, got {data!r:.80}")
        data = dict(data)
        what = f"step {data.get('step', '?')}"
        for key in ("relative_pose", "world_pose"):
            if data.get(key) is not None:
                data[key] = _pose(data[key], f"{what}: {key}")
        _known(cls, data, what)
        _check_types(cls, data, what)
        if data["outcome"] == ATTACHED and (
            data.get("relative_pose") is None or data.get("world_pose") is None
        ):
            raise PlanFormatError(f"{what}: an attached step needs relative_pose and world_pose")
        return cls(**data)


@dataclass(frozen=True, eq=False)
class AssemblyPlan:
    """One episode of a policy on one furniture, step by step, with its final success.

    :param part_names: names of the furniture's parts, in index order.
    :param initial_*: measures of the seed alone (before the first action).
    :param n_th: incorrectness threshold (points) of the reward; ``d_th`` its distance
        (metres).
    :param ended_by: ``"complete"`` (every part assembled), ``"reward"`` (the reward
        ended the episode, e.g. Alg. 1's incompleteness rule, also on the last allowed
        step) or ``"step limit"``.
    :param display_pose: (4, 4) world pose at which pictures draw the seed (see the
        module docstring).
    """

    furniture: str
    part_names: tuple[str, ...]
    seed: int
    reward: str
    n_th: int
    d_th: float
    max_steps: int
    deterministic: bool
    initial_incompleteness: float
    initial_incorrectness: int
    initial_chamfer: float
    steps: tuple[PlanStep, ...]
    total_reward: float
    sr_con: float
    sr_a: bool
    label_sr_con: float
    label_sr_a: bool
    ended_by: str
    display_pose: np.ndarray
    version: int = PLAN_VERSION

    @property
    def seed_name(self) -> str:
        return self.part_names[self.seed]

    @property
    def attached_steps(self) -> list[PlanStep]:
        return [s for s in self.steps if s.attached]

    def relative_poses(self, upto: int | None = None) -> dict[int, np.ndarray]:
        """Poses in the seed's frame of the parts assembled after step ``upto`` (all
        steps by default; 0: the seed alone), keyed by part index."""
        poses = {self.seed: np.eye(4)}
        for s in self.steps[: len(self.steps) if upto is None else upto]:
            if s.attached and s.relative_pose is not None:
                poses[s.part] = s.relative_pose
        return poses

    def to_dict(self) -> dict[str, Any]:
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        out["part_names"] = list(self.part_names)
        out["steps"] = [s.to_dict() for s in self.steps]
        out["display_pose"] = np.asarray(self.display_pose).tolist()
        return out

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2) + "\n"

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> AssemblyPlan:
        data = dict(data)
        version = data.get("version", PLAN_VERSION)
        if version != PLAN_VERSION:
            raise PlanFormatError(f"plan version {version!r}; this package reads {PLAN_VERSION}")
        names, steps = data.get("part_names", ()), data.get("steps", ())
        for key, value in (("part_names", names), ("steps", steps)):
            if not isinstance(value, (list, tuple)):
                raise PlanFormatError(f"plan: {key} must be a list, got {value!r:.80}")
        data["part_names"] = tuple(names)
        data["steps"] = tuple(PlanStep.from_dict(s) for s in steps)
        data["display_pose"] = _pose(data.get("display_pose"), "display_pose")
        _known(cls, data, "plan")
        _check_types(cls, data, "plan")
        n = len(data["part_names"])
        indices = [("plan: seed", data["seed"])]
        for step in data["steps"]:
            indices += [(f"step {step.step}: {k}", getattr(step, k)) for k in ("part", "onto")]
            if step.slot is not None:
                indices.append((f"step {step.step}: slot", step.slot))
        for label, index in indices:
            if not 0 <= index < n:
                raise PlanFormatError(f"{label} {index} is not a part index (0..{n - 1})")
        return cls(**data)


def _known(cls: type, data: dict[str, Any], what: str) -> dict[str, Any]:
    names = {f.name for f in fields(cls)}
    required = {
        f.name for f in fields(cls) if f.default is MISSING and f.default_factory is MISSING
    }
    missing = sorted(required - set(data))
    unknown = sorted(set(data) - names)
    if missing or unknown:
        raise PlanFormatError(f"{what}: missing fields {missing}, unknown fields {unknown}")
    return data


def _fits(value: Any, hint: Any) -> bool:
    """``value`` (as read from JSON, poses already arrays) is of the annotated type."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        return any(_fits(value, h) for h in typing.get_args(hint))
    if hint is type(None):
        return value is None
    if hint is bool:
        return isinstance(value, (bool, np.bool_))
    if hint is int:
        return isinstance(value, (int, np.integer)) and not isinstance(value, bool)
    if hint is float:
        number = (int, float, np.integer, np.floating)
        return isinstance(value, number) and not isinstance(value, bool)
    if hint is str:
        return isinstance(value, str)
    if hint is np.ndarray:
        return isinstance(value, np.ndarray)
    if origin is dict:
        key, item = typing.get_args(hint)
        return isinstance(value, dict) and all(
            _fits(k, key) and _fits(v, item) for k, v in value.items()
        )
    if origin is tuple:
        item = typing.get_args(hint)[0]
        return isinstance(value, tuple) and all(_fits(v, item) for v in value)
    return isinstance(value, hint)


def _check_types(cls: type, data: dict[str, Any], what: str) -> None:
    """:class:`PlanFormatError` naming the first field whose value is not of its type
    (a plan is read back by the plots, which would fail on it far from the file)."""
    hints = typing.get_type_hints(cls)
    for f in fields(cls):
        if f.name in data and not _fits(data[f.name], hints[f.name]):
            raise PlanFormatError(
                f"{what}: {f.name} must be {getattr(hints[f.name], '__name__', hints[f.name])}, "
                f"got {data[f.name]!r:.80}"
            )


def _pose(value: Any, what: str) -> np.ndarray:
    try:
        pose = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise PlanFormatError(f"{what}: not a 4x4 matrix: {exc}") from exc
    if pose.shape != (4, 4):
        raise PlanFormatError(f"{what}: expected a 4x4 matrix, got shape {pose.shape}")
    return pose


# --------------------------------------------------------------------------- files


def write_plan(plan: AssemblyPlan, path: str | Path) -> Path:
    """Write ``plan`` as JSON to ``path`` atomically; returns the path."""
    from assemblerl.training import atomic_write_text

    path = Path(path)
    atomic_write_text(path, plan.to_json())
    return path


def load_plan(path: str | Path) -> AssemblyPlan:
    """Read a plan written by :func:`write_plan`; :class:`PlanFormatError` when the
    file is missing or malformed."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise PlanFormatError(f"{path}: cannot read the plan: {exc}") from exc
    if not isinstance(data, dict):
        raise PlanFormatError(f"{path}: a plan is a JSON object, got {type(data).__name__}")
    try:
        return AssemblyPlan.from_dict(data)
    except PlanFormatError as exc:
        raise PlanFormatError(f"{path}: {exc}") from exc


# --------------------------------------------------------------------------- playing


def _recorder(
    policy: Policy | Callable[[AssemblyEnv, dict], int],
    deterministic: bool,
    states: list[AssemblyState],
) -> Callable[[AssemblyEnv, dict], int]:
    """A callable policy that notes the state before every action, then asks ``policy``
    (a callable, or an SB3 model with action masks when it is a MaskablePPO)."""
    from sb3_contrib import MaskablePPO

    def act(env: AssemblyEnv, obs: dict) -> int:
        assert env.state is not None
        states.append(env.state)
        if callable(policy) and not hasattr(policy, "predict"):
            return int(policy(env, obs))
        if isinstance(policy, MaskablePPO):
            masks = env.action_masks()
            return int(policy.predict(obs, deterministic=deterministic, action_masks=masks)[0])
        return int(policy.predict(obs, deterministic=deterministic)[0])

    return act


def make_plan(
    policy: Policy | Callable[[AssemblyEnv, dict], int],
    env: AssemblyEnv,
    deterministic: bool = True,
    seed: int | None = None,
) -> AssemblyPlan:
    """Play one episode of ``env`` with ``policy`` (an SB3 model or a function
    ``(env, obs) -> action``, as :func:`~assemblerl.evaluation.run_episode`) and
    write it down as an :class:`AssemblyPlan`."""
    states: list[AssemblyState] = []
    result = run_episode(
        _recorder(policy, deterministic, states), env, deterministic=deterministic, seed=seed
    )
    assert env.state is not None
    after = [*states[1:], env.state]
    furniture, truth = env.furniture, env.ground_truth
    steps = tuple(
        _step(n + 1, action, reward, info, before, state, furniture, truth)
        for n, (action, reward, info, before, state) in enumerate(
            zip(result.actions, result.rewards, result.infos, states, after, strict=True)
        )
    )
    first = env.scorer.score(states[0]).measures  # cached: the score reset() computed
    final = env.state
    if final.complete:
        ended_by = "complete"
    elif result.terminated:  # on the last allowed step too: the reward ended it
        ended_by = "reward"
    else:
        ended_by = "step limit"
    return AssemblyPlan(
        furniture=furniture.name,
        part_names=tuple(furniture.part_names),
        seed=furniture.seed,
        reward=env.reward_fn.name,
        # the reward's own n_th (reward_kwargs) when it has one, as the env's registration
        # follows it: the threshold drawn beside the rewards is the one they used
        n_th=int(getattr(env.reward_fn.config, "n_th", env.preset.n_th)),
        d_th=float(env.preset.d_th),
        max_steps=int(env.preset.max_steps),
        deterministic=deterministic,
        initial_incompleteness=float(first.incompleteness),
        initial_incorrectness=int(first.incorrectness),
        initial_chamfer=float(first.chamfer),
        steps=steps,
        total_reward=result.total_reward,
        sr_con=result.sr_con,
        sr_a=result.sr_a,
        label_sr_con=result.label_sr_con,
        label_sr_a=result.label_sr_a,
        ended_by=ended_by,
        display_pose=display_pose(furniture, truth, final.relative_poses(furniture), final),
    )


def _step(
    number: int,
    action: int,
    reward: float,
    info: dict[str, Any],
    before: AssemblyState,
    after: AssemblyState,
    furniture: Furniture,
    truth: GroundTruth,
) -> PlanStep:
    act = decode(action, furniture.n_parts, furniture.sites_per_part)
    ends = [(act.i, act.k), (act.j, act.l)]
    if before.in_assembly[act.j] and not before.in_assembly[act.i]:
        ends.reverse()
    (onto, onto_site), (part, site) = ends
    extra: dict[str, Any] = {}
    if info["outcome"] == ATTACHED:
        conn = after.connections[-1]
        verdict = truth.judge(after)[-1]
        slot = verdict.slot if verdict.slot >= 0 else None
        extra = {
            "correct": bool(info["correct"]),
            "label_correct": bool(truth.label_correct(conn)),
            "slot": slot,
            "slot_name": None if slot is None else furniture.parts[slot].name,
            "placement_error": float(verdict.error),
            "relative_pose": after.relative_poses(furniture)[conn.free].copy(),
            "world_pose": np.array(after.poses[conn.free]),
        }
    site_obj = furniture.parts[part].sites[site]
    onto_obj = furniture.parts[onto].sites[onto_site]
    return PlanStep(
        step=number,
        action=int(action),
        outcome=str(info["outcome"]),
        part=int(part),
        part_name=furniture.parts[part].name,
        site=int(site),
        site_name=site_obj.name,
        site_real=not site_obj.is_fake,
        onto=int(onto),
        onto_name=furniture.parts[onto].name,
        onto_site=int(onto_site),
        onto_site_name=onto_obj.name,
        onto_site_real=not onto_obj.is_fake,
        reward=float(reward),
        reward_terms={k: float(v) for k, v in info["reward_terms"].items()},
        incompleteness=float(info["incompleteness"]),
        incorrectness=int(info["incorrectness"]),
        chamfer=float(info["chamfer"]),
        n_assembled=int(info["n_assembled"]),
        sr_con=float(info["sr_con"]),
        sr_a=bool(info["sr_a"]),
        label_sr_con=float(info["label_sr_con"]),
        **extra,
    )


def display_pose(
    furniture: Furniture, truth: GroundTruth, relative: np.ndarray, state: AssemblyState
) -> np.ndarray:
    """(4, 4) world pose for the seed at which the assembled parts of ``state`` (poses
    ``relative`` to the seed, (N, 4, 4)) lie nearest their target slots: the seed's
    target pose times the inverse of one of the seed's symmetries (the identity first,
    kept on ties)."""
    targets = furniture.target_poses()
    t_seed = targets[furniture.seed]
    centres = [np.asarray(p.mesh.vertices).mean(axis=0) for p in furniture.parts]
    target_centres = [t[:3, :3] @ c + t[:3, 3] for t, c in zip(targets, centres, strict=True)]
    parts = [p for p in state.assembled_parts if p != furniture.seed]
    best, best_cost = t_seed, np.inf
    identity_first = sorted(truth.seed_symmetries, key=lambda g: not np.allclose(g, np.eye(4)))
    for g in identity_first:
        frame = t_seed @ np.linalg.inv(g)
        cost = 0.0
        for p in parts:
            pose = frame @ relative[p]
            centre = pose[:3, :3] @ centres[p] + pose[:3, 3]
            slots = truth.candidate_slots(p) or [p]
            cost += min(float(np.linalg.norm(centre - target_centres[q])) for q in slots)
        if cost < best_cost - 1e-9:
            best, best_cost = frame, cost
    return np.array(best)
