"""A run folder's networks on ONNX Runtime: the learned policies without importing torch.

``ultrahit export-onnx RUN`` (:mod:`.onnx_export`) writes the run's export into the cache
(:func:`export_dir`: ``.cache/onnx/NAME-HASH/``, or under ``$ULTRAHIT_CACHE``); :func:`load_onnx_run`
reads it into an :class:`OnnxRun`, which offers the policy what the torch loader's
:class:`~.run.LoadedRun` offers (:class:`~.run_folder.RuntimeModels`: NumPy in, NumPy out), so
the decision logic is one. The point is memory: ``import torch`` maps ~670 MB into a process
(its CUDA libraries even on a CPU-only machine), ``import onnxruntime`` ~30 MB, which is what
keeps the console inside its budget over a lab day (docs/experiments/console-memory.md).

An export is used only while it matches the run's checkpoints: the manifest records the SHA-256
of every checkpoint file it was made from, and :func:`export_problem` names what changed. The
sessions run on ONNX Runtime's CPU provider in float32, one thread each by default, without
spinning: the console runs a decision beside its 1 kHz simulation thread, and a spinning worker
would take that thread's core.
"""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from ...models.families import runtime_folders
from .perception import StatePerception
from .run_folder import (
    PERCEPTION_DIR,
    RunFolderError,
    read_run_json,
    read_runtime,
    read_source_size,
    resolve_run,
    window_length,
)

__all__ = ["CACHE_ENV", "EXPORT_DIR", "MANIFEST", "OnnxRun", "cache_dir", "export_dir", "export_problem",
           "load_onnx_run", "model_folders",
           "onnxruntime_available"]

EXPORT_DIR = "onnx"  #: the sub-folder of the cache that holds the ONNX exports
CACHE_ENV = "ULTRAHIT_CACHE"  #: environment variable naming the cache folder (default: .cache/ at the repository root)
MANIFEST = "manifest.json"
FORMAT = 1  #: the export layout this module reads
_CHECKPOINT_FILES = ("config.json", "model.safetensors")


def onnxruntime_available() -> bool:
    """Whether ``onnxruntime`` can be imported here."""
    try:
        import onnxruntime  # noqa: F401
    except ImportError:
        return False
    return True


# (resolved path, inode, size, mtime in ns) -> SHA-256: choosing a backend and then loading the
# export both check it, and a console loads a policy per scan batch; a file is read again only
# when it has changed.
_DIGESTS: dict[tuple[str, int, int, int], str] = {}


def _sha256(path: Path) -> str:
    st = path.stat()
    key = (str(path.resolve()), st.st_ino, st.st_size, st.st_mtime_ns)
    if key not in _DIGESTS:
        h = hashlib.sha256()
        with path.open("rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        _DIGESTS[key] = h.hexdigest()
    return _DIGESTS[key]


def file_digests(root: Path, folders: list[str]) -> dict[str, str]:
    """SHA-256 of the checkpoint files of ``folders`` (paths relative to ``root``)."""
    out = {}
    for folder in folders:
        for name in _CHECKPOINT_FILES:
            path = Path(root) / folder / name
            if path.is_file():
                out[f"{folder}/{name}"] = _sha256(path)
    return out


def cache_dir() -> Path:
    """Where derived files live: ``$ULTRAHIT_CACHE``, else ``.cache/`` at the repository root."""
    env = os.environ.get(CACHE_ENV)
    return Path(env).expanduser() if env else Path(__file__).resolve().parents[3] / ".cache"


def export_dir(root: str | os.PathLike[str]) -> Path:
    """The folder of a run folder's ONNX export: in the cache, named by the run folder's name and
    its resolved path. Outside the run folder, so that exporting never changes a run (a shipped
    model stays what is committed, a read-only install can still be exported)."""
    path = Path(root).resolve()
    return cache_dir() / EXPORT_DIR / f"{path.name}-{hashlib.sha1(str(path).encode()).hexdigest()[:12]}"


def model_folders(root: Path) -> list[str]:
    """Every checkpoint folder of the run (``stop/pretrained_model``, ``e2e/encoder/pretrained_model``...):
    an export made before one was added or removed is stale."""
    root = Path(root)
    found = [*root.glob("*/pretrained_model/config.json"), *root.glob("*/*/pretrained_model/config.json")]
    return sorted(p.parent.relative_to(root).as_posix() for p in found)


def _graph_files(manifest: dict[str, Any]) -> list[str]:
    files = [m["file"] for m in manifest.get("models", {}).values()]
    files += [e["file"] for e in manifest.get("encoders", {}).values() if e.get("file")]
    if manifest.get("perception"):
        files.append(manifest["perception"]["file"])
    return files


def _read_manifest(root: Path) -> dict[str, Any]:
    path = export_dir(root) / MANIFEST
    try:
        manifest = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise RunFolderError(f"{path} cannot be read ({e}): re-export with `ultrahit export-onnx {root}`") from None
    if manifest.get("format") != FORMAT:
        raise RunFolderError(f"{path} is export format {manifest.get('format')!r}, this version reads {FORMAT}: "
                             f"re-export with `ultrahit export-onnx {root}`")
    return manifest


def export_problem(run: str | os.PathLike[str] | None) -> str | None:
    """Why the run folder's ONNX export cannot be used (``None``: it can): absent, of another
    format, or made from checkpoints that have changed since."""
    root = resolve_run(run)
    if not (export_dir(root) / MANIFEST).is_file():
        return f"{root} has no ONNX export (write it with `ultrahit export-onnx {root}`)"
    try:
        manifest = _read_manifest(root)
    except RunFolderError as e:
        return str(e)
    recorded = manifest.get("sources") or {}
    if not recorded or not manifest.get("models"):
        return f"the ONNX export of {root} records no models: re-export with `ultrahit export-onnx {root}`"
    missing = [f for f in _graph_files(manifest) if not (export_dir(root) / f).is_file()]
    if missing:
        return (f"the ONNX export of {root} lacks {', '.join(missing[:3])}: re-export with "
                f"`ultrahit export-onnx {root}`")
    folders_now = model_folders(root)
    if folders_now != manifest.get("folders"):
        added = sorted(set(folders_now) - set(manifest.get("folders") or []))
        gone = sorted(set(manifest.get("folders") or []) - set(folders_now))
        what = "; ".join(x for x in (f"added {', '.join(added)}" if added else "",
                                     f"removed {', '.join(gone)}" if gone else "") if x)
        return (f"the ONNX export of {root} was made before its models changed ({what}): re-export with "
                f"`ultrahit export-onnx {root}`")
    folders = sorted({k.rsplit("/", 1)[0] for k in recorded})
    now = file_digests(root, folders)
    changed = sorted(k for k in set(recorded) | set(now) if recorded.get(k) != now.get(k))
    if changed:
        return (f"the ONNX export of {root} is older than its checkpoints ({', '.join(changed[:3])}"
                f"{'...' if len(changed) > 3 else ''} changed): re-export with `ultrahit export-onnx {root}`")
    return None


def new_session(path: Path, threads: int | None = 1) -> Any:
    """An ONNX Runtime CPU session on ``path``: ``threads`` intra-op threads (``None``: ONNX
    Runtime's default), no spinning, no memory arena (the inputs are small and fixed)."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.log_severity_level = 3
    so.intra_op_num_threads = int(threads) if threads else 0
    so.inter_op_num_threads = 1
    so.enable_cpu_mem_arena = False
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.add_session_config_entry("session.inter_op.allow_spinning", "0")
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


class OnnxRun:
    """The models of one run that a runtime policy needs, as ONNX Runtime sessions
    (:class:`~.run_folder.RuntimeModels`).

    Attributes:
        root / seq_len / source_size / runtime / encoder_keys / perception: as
            :class:`~.run.LoadedRun`'s.
        manifest: the export's ``manifest.json``.
    """

    backend = "onnx"

    def __init__(self, root: Path, seq_len: int, source_size: tuple[int, int] | None, runtime: dict[str, Any],
                 manifest: dict[str, Any], names: list[str], threads: int | None, perception: bool = True) -> None:
        self.root, self.seq_len, self.source_size, self.runtime = root, seq_len, source_size, runtime
        self.manifest = manifest
        folder = export_dir(root)

        def session(file: str) -> Any:
            try:
                return new_session(folder / file, threads)
            except Exception as e:  # onnxruntime's own errors (no such file, invalid protobuf) are not ValueErrors
                raise RunFolderError(f"ONNX Runtime cannot load {folder / file} ({str(e).splitlines()[0]}): "
                                     f"re-export with `ultrahit export-onnx {root}`") from None

        self._sessions = {n: session(manifest["models"][n]["file"]) for n in names}
        self._inputs = {n: tuple(manifest["models"][n]["inputs"]) for n in names}
        # Models that read one encoder share one key: the first model loaded that reads it, as
        # the torch loader keys them.
        owner_key: dict[str, str] = {}
        self.encoder_keys: dict[str, str] = {}
        self._encoders: dict[str, dict[str, Any]] = {}
        self._encoder_sessions: dict[str, Any] = {}
        for n in names:
            owner = manifest["models"][n]["encoder"]
            if owner not in owner_key:
                owner_key[owner] = n
                entry = manifest["encoders"][owner]
                self._encoders[n] = entry
                if entry["file"]:
                    self._encoder_sessions[n] = session(entry["file"])
            self.encoder_keys[n] = owner_key[owner]
        self.perception: StatePerception | None = None
        p = manifest.get("perception") if perception else None
        if p is not None:
            estimator = session(p["file"])
            self.perception = StatePerception(lambda x: estimator.run(None, {"frames": x})[0], p["target_names"],
                                              p["img_size"], set(p["binary_targets"]))

    @property
    def encoder_sizes(self) -> dict[str, int]:
        """Encoder key -> its input size."""
        return {k: int(e["img_size"]) for k, e in self._encoders.items()}

    def privileged(self, key: str) -> bool:
        """Whether the encoder ``key`` reads the expert's state rather than an image."""
        return bool(self._encoders[key]["privileged"])

    def has(self, name: str) -> bool:
        """Whether the model ``name`` was loaded."""
        return name in self._sessions

    def encode(self, key: str, images: np.ndarray) -> np.ndarray:
        """Frames ``[N, 1, S, S]`` -> features ``[N, F]`` of encoder ``key``."""
        session = self._encoder_sessions.get(key)
        if session is None:
            raise RuntimeError(f"encoder {key!r} reads the expert's state, not images: push its features")
        return session.run(None, {"frames": np.ascontiguousarray(images, dtype=np.float32)})[0]

    def _run(self, name: str, **inputs: np.ndarray) -> np.ndarray:
        return self._sessions[name].run(None, {k: inputs[k] for k in self._inputs[name]})[0]

    def stop_logits(self, name: str, features: np.ndarray, stage: int) -> np.ndarray:
        """The Stop Model ``name``'s logits ``[1, 2]``."""
        return self._run(name, features=np.asarray(features, dtype=np.float32),
                         stage=np.array([int(stage)] * len(features), dtype=np.int64))

    def head_logits(self, name: str, features: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """A gate's or corrector's logits ``[1, C]``."""
        return self._run(name, features=np.asarray(features, dtype=np.float32),
                         actions=np.asarray(actions, dtype=np.int64))

    def e2e_logits(self, features: np.ndarray, stage: int) -> np.ndarray:
        """The E2E baseline's logits ``[1, 13]``."""
        return self._run("e2e", features=np.asarray(features, dtype=np.float32),
                         stage=np.array([int(stage)] * len(features), dtype=np.int64))


def load_onnx_run(run: str | os.PathLike[str] | None, kind: str = "hierarchy", seq_len: int | None = None,
                  threads: int | None = 1) -> OnnxRun:
    """Load the models a runtime policy needs from the run folder's ONNX export (``None``: the
    default run), as :func:`~.run.load_run` does from its checkpoints.

    Raises :class:`~.run_folder.RunFolderError` when the export is absent, stale, unreadable or
    lacks a model the policy needs, and ``ValueError`` (with what to install) without onnxruntime.
    """
    runtime_folders(kind, 1)  # an unknown kind is refused before anything loads
    if not onnxruntime_available():
        raise ValueError("the onnx backend needs onnxruntime (`pip install onnxruntime`, part of the project's "
                         "dependencies); or use backend torch")
    root = resolve_run(run)
    problem = export_problem(root)
    if problem is not None:
        raise RunFolderError(problem)
    manifest = _read_manifest(root)
    meta = read_run_json(root)
    T = window_length(kind, seq_len, meta)
    names = list(runtime_folders(kind, T))
    if "stop" in names and "stop_s2" in manifest["models"]:
        names.append("stop_s2")
    missing = [n for n in names if n not in manifest["models"]]
    if missing:
        raise RunFolderError(f"the ONNX export of {root} lacks {', '.join(missing)} (it has "
                             f"{', '.join(sorted(manifest['models']))}): re-export with `ultrahit export-onnx {root}`")
    out = OnnxRun(root, T, read_source_size(root, names, meta), read_runtime(root, meta), manifest, names, threads,
                  perception=kind != "e2e")
    if out.perception is not None and not all(out.privileged(k) for k in out.encoder_sizes):
        raise RunFolderError(f"run folder {root} has a {PERCEPTION_DIR}/ folder but its models were trained on "
                             f"images: perception feeds only heads trained on the expert's state (--preset state)")
    return out

