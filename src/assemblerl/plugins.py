"""Names of one's own: ``MODULE:NAME`` wherever a reward or part-encoder name is asked for.

Gymnasium's convention for ``gym.make("module:Env-v0")``: ``MODULE`` is imported first,
and importing it registers ``NAME`` (a reward with
:func:`~assemblerl.reward.register_reward`, an encoder in
:data:`~assemblerl.features.ENCODERS`). A plain name is looked up as it is. The
registries stay where they are; this module only reads a spec and imports its module.
Worker processes (grids, vectorised envs) import it again, so it must be importable
there too: installed, or on ``PYTHONPATH``.
"""

from __future__ import annotations

import importlib

from assemblerl.errors import ArgumentError


def split_spec(spec: str, kind: str) -> tuple[str | None, str]:
    """``"my_rewards:mine"`` -> ``("my_rewards", "mine")``; a plain name -> ``(None,
    name)``. :class:`ArgumentError` (naming ``kind``, e.g. ``"reward"``) for a malformed
    spec."""
    module, sep, name = spec.rpartition(":")
    if not sep:
        return None, spec
    if not module or not name or ":" in module:
        raise ArgumentError(f"{kind} {spec!r} must read NAME or MODULE:NAME")
    return module, name


def spec_basename(spec: str, kind: str) -> str:
    """The registered name of a spec (``"my_rewards:mine"`` -> ``"mine"``)."""
    return split_spec(spec, kind)[1]


def import_spec(spec: str, kind: str) -> tuple[str | None, str]:
    """Import the module of ``spec`` (if it names one) and return ``(module, name)``.

    A module that cannot be found is an :class:`ArgumentError` saying how to make it
    importable; a module that is found but fails to import (a dependency of its own
    missing, a bug) raises what it raised, traceback and all."""
    module, name = split_spec(spec, kind)
    if module is not None:
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as exc:
            missing = exc.name or ""
            if not missing or not (module == missing or module.startswith(missing + ".")):
                raise
            raise ArgumentError(
                f"{kind} {spec!r}: cannot import module {module!r} ({exc}); it must be "
                "installed or on PYTHONPATH (the assemblerl command does not add the "
                f"current folder: run PYTHONPATH=FOLDER assemblerl ..., FOLDER holding "
                f"{missing.replace('.', '/')}.py or its package)"
            ) from None
    return module, name


def unknown_name(spec: str, module: str | None, name: str, kind: str, valid: list[str]) -> str:
    """The message of an unknown name, saying which module failed to register it."""
    where = f" (module {module!r} registered no {kind} {name!r})" if module else ""
    return f"unknown {kind} {spec!r}{where}; valid: {valid}"
