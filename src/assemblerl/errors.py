"""Typed errors. Every error names the file, element or value that caused it."""

from __future__ import annotations


class AssemblerlError(Exception):
    """Base class of all errors raised by assemblerl."""


class AssemblerlWarning(UserWarning):
    """Base class of assemblerl's warnings about the user's input (the CLI shows them as
    one ``warning:`` line)."""


class FurnitureScaleWarning(AssemblerlWarning):
    """A loaded furniture whose size is implausible in metres (the unit every distance
    of the rewards, such as ``d_th`` = 1.5 cm, is given in): most likely meshes and poses
    in millimetres or centimetres. Names the file and the size."""


class NoUpdateWarning(AssemblerlWarning):
    """A training run whose steps fit in one rollout (``steps <= n_steps * n_envs``):
    PPO updates the policy after each full rollout and a run ends at its last step,
    before the update of the rollout it is in, so the run makes no update and its final
    model is the initial policy."""


class VacuousThresholdWarning(AssemblerlWarning):
    """A derived ``n_th`` (incorrectness threshold) of at least the cloud's point count:
    at that density and ``d_th`` even a perfect assembly has so many points beyond
    ``d_th`` that the incorrectness check can reject no step. Names the furniture and
    the settings."""


class FurnitureFormatError(AssemblerlError, ValueError):
    """A furniture file (XML or mesh) is malformed, incomplete or inconsistent.

    :param path: the file at fault.
    :param message: what is wrong, naming the element or attribute.
    """

    def __init__(self, path: object, message: str) -> None:
        self.path = str(path)
        self.message = message
        super().__init__(f"{self.path}: {message}")


class UnknownFurnitureError(AssemblerlError, KeyError):
    """A furniture name that is not in the library.

    :param name: the name asked for.
    :param known: the names that the library does hold.
    """

    def __init__(self, name: str, known: list[str]) -> None:
        self.name = name
        self.known = sorted(known)
        shown = ", ".join(self.known[:40]) + (" ..." if len(self.known) > 40 else "")
        super().__init__(f"unknown furniture {name!r}; known: {shown}")

    def __str__(self) -> str:  # KeyError would quote the whole message
        return str(self.args[0])


class ArgumentError(AssemblerlError, ValueError):
    """An argument with an unknown name (the message lists the valid ones) or a value
    outside what it accepts, e.g. an unknown reward, registration mode or encoder."""


MAX_SEED = 2**32 - 1
"""The largest seed numpy's legacy seeding and Gymnasium's ``reset(seed=)`` take."""


def seed_problem(label: str, seed: object) -> str | None:
    """Why ``seed`` (named ``label`` in the message) is no seed, or None: a whole number
    in 0 .. :data:`MAX_SEED`."""
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= MAX_SEED:
        return f"{label} must be a whole number in 0..{MAX_SEED}, got {seed!r}"
    return None


class InvalidActionError(AssemblerlError, ValueError):
    """An action index or tuple outside the action space (not to be confused with an
    action that is in the space but invalid in the current state, which is an outcome)."""
