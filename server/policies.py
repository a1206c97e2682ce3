"""Which autonomous policy the console runs, and the policy instances it hands to scans.

``ultrahit serve --policy NAME [--run DIR]`` names the default autonomous policy. Without
``--policy`` the console prefers the learned ``ultrahit`` policy when its model folder (the
shipped ``models/ultrahit-cpu/``, ``$ULTRAHIT_MODEL`` or ``--run``) loads, else the privileged
``expert``. A model whose ``SHIPPED.json`` says ``"console_default": false`` (shipped below the
closed-loop bar) loads and stays selectable, but the default is then the ``expert``.
:class:`AutonomyChoice` says which one it chose and why (logged, in the state
snapshot, on both pages).

Loading a learned run folder takes a second or more, so :class:`PolicyPool` keeps the loaded
instances: a scan takes one out and the scan's policy thread gives it back when it exits (two
scans never share an instance, so a late ``act`` of an aborted scan cannot touch the history of
the next one). A missing or mismatched run folder is a
:class:`~ultrahit.policies.learned.run.RunFolderError` (a ``ValueError`` with one line), which
the CLI answers with exit status 2. The REST API says whose folder it was
(:meth:`PolicyPool.take_requested`): a folder the client named that is not there is a 404, one
that does not fit the policy a 422, and the console's own model not fitting it a 409 (the
request is fine; the console, as configured, cannot serve it).
"""
from __future__ import annotations

import json
import logging
import os
import threading
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from ultrahit.policies import Policy, available_policies, make_policy
from ultrahit.policies.registry import LEARNED_POLICIES, takes_run_folder

from .errors import Conflict, ConsoleError, InvalidRequest, NotFound

log = logging.getLogger(__name__)

#: The policy the console prefers when a trained model loads, and its fallback.
PREFERRED, FALLBACK = "ultrahit", "expert"


@dataclass(frozen=True)
class AutonomyChoice:
    """The default autonomous policy: ``policy``, its run folder (learned policies; ``None``:
    the default model folder), ``reason`` (one line for the log and the pages) and whether the
    operator chose it (``--policy``) or the console did."""

    policy: str
    run: str | None
    reason: str
    chosen_by: str  # "operator" | "console"
    learned: bool

    def public(self) -> dict[str, Any]:
        return asdict(self)


def check_policy_name(name: str) -> str:
    """``name`` if registered, else an :class:`InvalidRequest` listing the valid names."""
    names = available_policies()
    if name not in names:
        raise InvalidRequest(f"unknown policy {name!r}; available: {sorted(names)}")
    return name


def _run_key(run: str | os.PathLike[str] | None) -> str | None:
    return None if run is None else str(Path(run).expanduser().resolve())


def _named_run_key(run: str | os.PathLike[str]) -> str:
    """The key of a run folder a client named; NotFound when no run folder is there (nothing,
    a file, or a folder that holds no trained model, such as ``~`` or ``/``)."""
    from ultrahit.policies.learned.run_folder import PRETRAINED
    try:
        path = Path(run).expanduser()
        if path.is_dir():
            if any(path.glob(f"*/{PRETRAINED}/config.json")):
                return str(path.resolve())
            what = f"holds no trained model (*/{PRETRAINED}/), so it is not a run folder"
        else:
            what = "is a file, not a run folder" if path.exists() else "does not exist"
    except (OSError, ValueError, RuntimeError):  # no file system holds it (a NUL byte, too long, ~nobody)
        what = "does not exist"
    raise NotFound(f"run folder {str(run)!r} {what} (a folder written by `ultrahit train --out`)")


class PolicyPool:
    """Loaded policy instances by ``(name, run)``, taken by a scan and given back after it.

    Args:
        default_run: run folder of learned policies when a request names none (``None``: the
            policies' own default, ``models/ultrahit-cpu/`` or ``$ULTRAHIT_MODEL``).
        keep: idle instances kept per ``(name, run)`` (each learned one holds its models).
        evaluate_all: learned policies run every head at every decision (the gate and the
            corrector even when the Stop Model stops, the corrector on routine steps), so the
            live pages can always show them; the decisions are the same, only slower. The live
            console sets it; scripted trials do not.
        image_size: ``(H, W)`` of the simulator's B-mode frames: a learned run trained on
            another size is refused when it loads (not at its first decision).
        backend: what runs the learned policies' networks (``auto``, ``onnx``, ``torch``).
    """

    def __init__(self, default_run: str | os.PathLike[str] | None = None, keep: int = 1,
                 evaluate_all: bool = False, image_size: tuple[int, int] | None = None, backend: str = "auto"):
        self.default_run = None if default_run is None else str(default_run)
        self.backend = backend
        self.image_size = None if image_size is None else (int(image_size[0]), int(image_size[1]))
        self.keep = keep
        self.evaluate_all = evaluate_all
        self._idle: dict[tuple[str, str | None], list[Policy]] = {}
        self._lock = threading.Lock()

    def key(self, name: str, run: str | os.PathLike[str] | None = None) -> tuple[str, str | None]:
        """The pool key; a run folder for a policy that takes none is an :class:`InvalidRequest`,
        a named run folder that is not there a :class:`NotFound`."""
        check_policy_name(name)
        if not takes_run_folder(name):
            if run is not None:
                raise InvalidRequest(f"policy {name!r} takes no run folder; the learned policies "
                                     f"({', '.join(LEARNED_POLICIES)}) do")
            return name, None
        return name, (_named_run_key(run) if run is not None else _run_key(self.default_run))

    def take(self, name: str, run: str | os.PathLike[str] | None = None) -> tuple[Policy, tuple[str, str | None]]:
        """An idle instance, or a new one (loads a learned run: RunFolderError when it cannot)."""
        k = self.key(name, run)
        with self._lock:
            idle = self._idle.get(k)
            if idle:
                return idle.pop(), k
        if not takes_run_folder(name):
            return make_policy(name), k
        pol = make_policy(name, run=k[1], evaluate_all=self.evaluate_all, backend=self.backend)
        self._check_fits(pol)
        return pol, k

    def take_requested(self, name: str, run: str | None = None) -> tuple[Policy, tuple[str, str | None]]:
        """:meth:`take` for a client's request: a run folder that does not load is refused with
        the status that says whose it is (see the module docstring)."""
        try:
            return self.take(name, run)
        except ValueError as e:  # RunFolderError: one line saying what is wrong with the folder
            if run is None:
                raise Conflict(f"{e} (this console's model cannot run {name!r}: name a run folder that fits "
                               "with 'run')") from None
            raise InvalidRequest(str(e)) from None

    def _check_fits(self, policy: Policy) -> None:
        """A run trained on other image sizes cannot read this simulator's frames."""
        models = getattr(policy, "models", None)
        want = getattr(models, "source_size", None)
        if self.image_size is None or want is None or tuple(want) == self.image_size:
            return
        from ultrahit.policies.learned.run_folder import RunFolderError
        raise RunFolderError(f"the run {models.root} was trained on {want[0]}x{want[1]} images, this console's "
                             f"simulator renders {self.image_size[0]}x{self.image_size[1]}")

    def give_back(self, key: tuple[str, str | None], policy: Policy) -> None:
        """Return an instance whose scan thread has exited (called from that thread).

        It is reset without a context first: idle, it holds nothing of its last scan (a
        privileged policy would keep that subject's anatomy alive past ``subjects_kept``). One
        that cannot reset without a context (the expert) is not kept: it is cheap to make again.
        """
        try:
            policy.reset()
        except Exception:
            return
        with self._lock:
            idle = self._idle.setdefault(key, [])
            if len(idle) < self.keep:
                idle.append(policy)

    def idle_count(self) -> int:
        with self._lock:
            return sum(len(v) for v in self._idle.values())


def choose_default(pool: PolicyPool, policy: str | None, run: str | os.PathLike[str] | None) -> AutonomyChoice:
    """Decide the default autonomous policy (see the module docstring).

    An operator's ``policy`` (and ``run``) must load: a bad name or run folder raises (a
    ``ValueError``; ``ultrahit serve`` exits with status 2). Without ``policy`` the console
    tries ``ultrahit`` and falls back to ``expert`` with the reason. The loaded instance is
    kept in ``pool`` for the first scan.
    """
    if policy is not None:
        try:
            k = pool.key(policy, run)
        except ConsoleError as e:  # an unknown name, a run folder it does not take or that is not there
            raise ValueError(e.message) from None
        if takes_run_folder(policy):
            from ultrahit.policies.learned.run_folder import default_run_dir
            inst, k = pool.take(policy, run)  # RunFolderError (a ValueError) when it cannot load
            pool.give_back(k, inst)
            where = k[1] or str(default_run_dir())
            return AutonomyChoice(policy, where, f"named by --policy; model loaded from {where}{_on(inst)}",
                                  "operator", True)
        return AutonomyChoice(policy, None, "named by --policy", "operator", False)
    from ultrahit.policies.learned.run_folder import default_run_dir
    try:
        inst, k = pool.take(PREFERRED, run)
    except ValueError as e:  # RunFolderError: no (usable) model, the expert scans instead
        return AutonomyChoice(FALLBACK, None, f"{PREFERRED} unavailable, using {FALLBACK}: {e}", "console", False)
    pool.give_back(k, inst)
    where = k[1] or str(default_run_dir())
    held_back = _held_back(Path(where))
    if held_back:  # loads, but its own card says it does not scan well enough to be the default
        return AutonomyChoice(FALLBACK, None, f"{PREFERRED} model at {where} is not the console default "
                              f"({held_back}); using {FALLBACK} (choose {PREFERRED} in the policy list, "
                              f"or `ultrahit serve --policy {PREFERRED}`)", "console", False)
    return AutonomyChoice(PREFERRED, where, f"trained model loaded from {where}{_on(inst)}", "console", True)


def _on(policy: Policy) -> str:
    """`` on ONNX Runtime`` / `` on torch``: which backend runs a learned policy's networks."""
    backend = getattr(getattr(policy, "models", None), "backend", None)
    return {"onnx": " on ONNX Runtime", "torch": " on torch"}.get(backend, "")


def _held_back(run: Path) -> str | None:
    """The reason a shipped model folder gives for not being the console's default, if any.

    ``scripts/ship_model.py --not-console-default REASON`` writes it into ``SHIPPED.json``: a
    model below the closed-loop bar still ships (it is measured and selectable), but a
    sonographer's one-click scan keeps the policy that scans."""
    try:
        meta = json.loads((run / "SHIPPED.json").read_text())
    except (OSError, ValueError):
        return None
    if isinstance(meta, dict) and meta.get("console_default") is False:
        return str(meta.get("console_default_reason") or "held back by its card")
    return None
