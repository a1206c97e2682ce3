"""The registry the console, the CLI and the trial runners look policies up in.

The built-in policies are listed here (imported lazily, so that importing the registry never
pulls in heavy modules); the policies themselves never import the registry, so the registry
and its members form no import cycle. The learned policies (``ultrahit``, ``ultrahit-single``,
``e2e-single``) are listed by name and their torch module is imported only when one is built.
Policies defined elsewhere are added with :func:`register_policy` by the module that defines them.

A policy class carries ``name`` and a one-line ``description``.
"""
from __future__ import annotations

from typing import Any, Callable

from ..core.decisions import Policy
from ..models.families import LEARNED_POLICIES as _LEARNED
from ..models.families import resolve

Factory = Callable[..., Policy]

# Policies added at run time by register_policy (name -> description, factory).
_EXTRA: dict[str, tuple[str, Factory]] = {}


# The learned policies: name -> description, from the family table (ultrahit.models.families),
# which names each one's class by a dotted path: their module imports torch and loads a run
# folder, so it is imported only when one is built, and listing the policies stays light. Each
# takes a trained run folder: ``make_policy(name, run=DIR)``.
LEARNED_POLICIES: dict[str, str] = {name: spec.description for name, spec in _LEARNED.items()}


def _learned_factory(path: str) -> Factory:
    def build(**kwargs: Any) -> Policy:
        return resolve(path)(**kwargs)
    return build


def takes_run_folder(name: str) -> bool:
    """True for the policies built from a trained run folder (``run=`` keyword)."""
    return name in LEARNED_POLICIES


def refuses_run_folder(name: str) -> bool:
    """True for the built-in policies that take no run folder (the rule-based ones, the
    expert); a policy registered elsewhere may take one, so it is never refused here."""
    return name in _builtin() and not takes_run_folder(name)


def _builtin() -> dict[str, tuple[str, Factory]]:
    """The built-in policies: name -> (description, factory)."""
    from .expert import Expert
    from .rule_based import RuleBasedExplore, StandardizedPathExecutor
    table = {cls.name: (cls.description, cls) for cls in (StandardizedPathExecutor, RuleBasedExplore, Expert)}
    table.update({n: (spec.description, _learned_factory(spec.factory)) for n, spec in _LEARNED.items()})
    return table


def _all() -> dict[str, tuple[str, Factory]]:
    return {**_builtin(), **_EXTRA}


def register_policy(name: str, description: str) -> Callable[[Factory], Factory]:
    """Class decorator / factory registration: ``make_policy(name, **kwargs)`` builds it.

    A name already taken by a built-in policy is refused (ValueError) rather than shadowed.
    """
    def deco(factory: Factory) -> Factory:
        if name in _builtin():
            raise ValueError(f"policy name {name!r} is taken by a built-in policy")
        _EXTRA[name] = (description, factory)
        return factory
    return deco


def available_policies() -> dict[str, str]:
    """Registered policy names and one-line descriptions."""
    return {k: v[0] for k, v in sorted(_all().items())}


def make_policy(name: str, **kwargs: Any) -> Policy:
    """Build a registered policy by name; unknown names list the valid ones."""
    table = _all()
    if name not in table:
        raise ValueError(f"unknown policy {name!r}; available: {sorted(table)}")
    return table[name][1](**kwargs)
