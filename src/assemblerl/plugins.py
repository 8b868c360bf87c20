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
from collections.abc import Mapping
from typing import Any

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


def import_spec(
    spec: str, kind: str, registry: Mapping[str, Any] | None = None
) -> tuple[str | None, str]:
    """Import the module of ``spec`` (if it names one) and return ``(module, name)``.

    A module that cannot be found is an :class:`ArgumentError` saying how to make it
    importable; a module that is found but fails to import (a dependency of its own
    missing, a bug) raises what it raised, traceback and all. ``registry``: the names
    the import adds to it are remembered as the module's (see :func:`lookup_spec`)."""
    module, name = split_spec(spec, kind)
    if module is not None:
        before = dict(registry) if registry is not None else {}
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
        if registry is not None:
            added = {k for k, v in registry.items() if before.get(k) is not v}
            _REGISTERED.setdefault((id(registry), module), set()).update(added)
    return module, name


_REGISTERED: dict[tuple[int, str], set[str]] = {}
"""(registry, module) -> the names that importing the module added to the registry."""


def _belongs(value: Any, module: str, name: str, registry: Mapping[str, Any]) -> bool:
    """Did ``module`` register ``value`` under ``name``: the name was added while
    :func:`import_spec` imported it, or the value was defined in the module or its
    package (for a module imported before the first spec named it, whose import this
    module did not see)."""
    if name in _REGISTERED.get((id(registry), module), ()):
        return True
    defined = getattr(value, "__module__", None)
    return isinstance(defined, str) and (defined == module or defined.startswith(module + "."))


def lookup_spec(spec: str, kind: str, registry: Mapping[str, Any]) -> Any:
    """What ``registry`` holds under ``spec`` (``NAME``, or ``MODULE:NAME``, whose module
    is imported first). :class:`ArgumentError`, listing the registered names, for an
    unknown name, and for a ``MODULE:NAME`` whose module did not register ``NAME``:
    ``json:cd`` is not the built-in ``cd``, else a plugin that registers a misspelt
    name would quietly run the built-in one. (A module imported before the first spec
    named it, that registers a value defined in another package, is not recognised as
    its registrar: name it by its plain name.)"""
    module, name = import_spec(spec, kind, registry)
    value = registry.get(name)
    if value is None or (module is not None and not _belongs(value, module, name, registry)):
        raise ArgumentError(unknown_name(spec, module, name, kind, sorted(registry)))
    return value


def unknown_name(spec: str, module: str | None, name: str, kind: str, valid: list[str]) -> str:
    """The message of an unknown name, saying which module failed to register it."""
    where = f" (module {module!r} registered no {kind} {name!r})" if module else ""
    return f"unknown {kind} {spec!r}{where}; valid: {valid}"
