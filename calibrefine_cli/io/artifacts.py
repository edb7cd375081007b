"""Work-directory artifacts: atomic writes, Parquet/NPZ/JSON helpers and stage manifests.

Every stage writes its outputs to temporary files and renames them into place, then writes
`manifest.json` last. A stage without a manifest (killed, failed) is stale, so nothing half-written
ever looks valid. The manifest records the stage parameters, its inputs' fingerprints, the tool
version, timings, counts and each output's size and SHA-1; `stage_is_current` compares all of these, and a
stage reading an upstream stage's outputs (`stage_run_id`) refuses ones that changed since they were written.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import os
import tempfile
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, TypeVar

import numpy as np

from calibrefine_cli import __version__
from calibrefine_cli.errors import ArtifactError

MANIFEST = "manifest.json"


@functools.cache
def _umask() -> int:
    """The process's umask, read once: from /proc on Linux (nothing changes it), else by setting it and putting
    it back (at the first write, before any worker thread writes)."""
    with contextlib.suppress(OSError, ValueError):
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def file_mode(executable: bool = False) -> int:
    """The mode a new file gets from the umask: 0o666 (0o777 for a script) less the umask's bits."""
    return (0o777 if executable else 0o666) & ~_umask()


@contextlib.contextmanager
def atomic_path(target: Path, executable: bool = False) -> Iterator[Path]:
    """Yield a temporary path beside `target`; rename it onto `target` only if the block succeeds. The file
    gets the mode an ordinary new file would (the umask's, not mkstemp's 0600; `executable` for scripts)."""
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError) as error:
        raise ArtifactError(
            f"{target}: cannot create its folder, {error.filename} is a file, not a directory; choose another path"
        ) from error
    handle, temporary = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    os.close(handle)
    temp_path = Path(temporary)
    try:
        yield temp_path
        if temp_path.exists():
            os.chmod(temp_path, file_mode(executable))
        os.replace(temp_path, target)
    except OSError as error:
        if error.filename is None or str(error.filename) == str(temp_path):  # name the file the user knows
            raise OSError(error.errno, error.strerror, str(target)) from error
        raise
    finally:
        if temp_path.exists():
            temp_path.unlink()


@contextlib.contextmanager
def atomic_open(target: Path, mode: str = "wb", executable: bool = False) -> Iterator[IO[Any]]:
    """Open a temporary file for writing that replaces `target` atomically on success."""
    with atomic_path(target, executable) as temp_path, open(temp_path, mode) as stream:
        yield stream


def json_text(payload: Any) -> str:
    """Standard JSON (RFC 8259) of `payload`, indented: NumPy values as plain numbers and lists, paths as
    strings, and NaN or infinite floats as null, since many parsers (JavaScript, Go, serde) reject NaN."""
    loose = json.dumps(payload, default=_json_default)
    plain = json.loads(loose, parse_constant=lambda _: None)
    return json.dumps(plain, indent=2, allow_nan=False)


def write_json(target: Path, payload: Mapping[str, Any]) -> None:
    """Write `payload` as standard JSON (`json_text`: NaN as null), atomically."""
    with atomic_open(target, "w") as stream:
        stream.write(json_text(payload) + "\n")


def read_json(path: Path) -> dict[str, Any]:
    try:
        with open(path) as stream:
            data = json.load(stream)
    except FileNotFoundError as error:
        raise ArtifactError(f"{path}: missing; run the stage that writes it first") from error
    except IsADirectoryError as error:
        raise ArtifactError(
            f"{path}: is a directory, not a JSON file; remove it and rerun its stage"
        ) from error
    except UnicodeDecodeError as error:
        raise ArtifactError(f"{path}: not a text (JSON) file; rerun its stage with --force") from error
    except json.JSONDecodeError as error:
        raise ArtifactError(f"{path}: not valid JSON ({error}); rerun its stage with --force") from error
    if not isinstance(data, dict):
        raise ArtifactError(f"{path}: expected a JSON object; rerun its stage with --force")
    return data


def _json_default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serializable: {type(value).__name__}")


def write_table(target: Path, columns: Mapping[str, Any]) -> None:
    """Write a dict of equal-length columns as a Parquet table, atomically."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    arrays = {name: _to_arrow(value) for name, value in columns.items()}
    table = pa.table(arrays)
    with atomic_path(target) as temp_path:
        pq.write_table(table, temp_path)


def _to_arrow(value: Any) -> Any:
    import pyarrow as pa

    if isinstance(value, np.ndarray) and value.ndim == 2:
        return pa.array(list(value), type=pa.list_(pa.from_numpy_dtype(value.dtype)))
    if isinstance(value, np.ndarray):
        return pa.array(value)
    return pa.array(value)


def read_table(path: Path) -> dict[str, np.ndarray]:
    """Read a Parquet table into a dict of numpy columns (list columns become 2-D arrays)."""
    import pyarrow.parquet as pq

    if not path.exists():
        raise ArtifactError(f"{path}: missing; run the stage that writes it first")
    try:
        table = pq.read_table(path)
    except Exception as error:  # pyarrow raises several unrelated types for corrupt files
        raise ArtifactError(f"{path}: unreadable Parquet ({error}); rerun its stage with --force") from error
    columns: dict[str, np.ndarray] = {}
    for name in table.column_names:
        column = table.column(name)
        if str(column.type).startswith("list"):
            values = column.to_pylist()
            columns[name] = np.array(values) if values else np.zeros((0, 0))
        else:
            columns[name] = column.to_numpy(zero_copy_only=False)
    return columns


def rows_by_frame(frame: np.ndarray, frames: int) -> list[np.ndarray]:
    """Per frame 0 .. frames - 1, the row indices (ascending) of a table whose `frame` column is (N,) int."""
    frame = np.asarray(frame, np.int64)
    order = np.argsort(frame, kind="stable")
    splits = np.searchsorted(frame[order], np.arange(frames + 1))
    return [order[splits[i] : splits[i + 1]] for i in range(frames)]


def write_npz(target: Path, arrays: Mapping[str, np.ndarray]) -> None:
    with atomic_path(target) as temp_path, open(temp_path, "wb") as stream:
        payload: dict[str, Any] = {name: np.asarray(value) for name, value in arrays.items()}
        np.savez(stream, **payload)


def read_npz(path: Path) -> dict[str, np.ndarray]:
    if not path.exists():
        raise ArtifactError(f"{path}: missing; run the stage that writes it first")
    try:
        with np.load(path, allow_pickle=False) as data:
            return {name: data[name] for name in data.files}
    except Exception as error:
        raise ArtifactError(f"{path}: unreadable NPZ ({error}); rerun its stage with --force") from error


def file_fingerprint(path: Path) -> str:
    """A content fingerprint: SHA-256 over size, the first and last MiB (fast for large bags)."""
    digest = hashlib.sha256()
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    for item in files:
        size = item.stat().st_size
        digest.update(f"{item.name}:{size}".encode())
        with open(item, "rb") as stream:
            digest.update(stream.read(1 << 20))
            if size > 2 << 20:
                stream.seek(-(1 << 20), os.SEEK_END)
                digest.update(stream.read(1 << 20))
    return digest.hexdigest()[:20]


def params_digest(params: Mapping[str, Any]) -> str:
    text = json.dumps(params, sort_keys=True, default=_json_default)
    return hashlib.sha256(text.encode()).hexdigest()[:20]


@dataclass
class StageRun:
    """Book-keeping of one stage execution; `finish` writes the manifest atomically."""

    stage_dir: Path
    stage: str
    params: dict[str, Any]
    inputs: dict[str, str]
    started: float

    def finish(
        self, outputs: list[str], counts: Mapping[str, Any], extra: Mapping[str, Any] | None = None
    ) -> str:
        sizes, digests = {}, {}
        for name in outputs:
            path = self.stage_dir / name
            if not path.exists():
                raise ArtifactError(f"{path}: stage {self.stage} did not write it")
            sizes[name] = path.stat().st_size
            digests[name] = content_digest(path)
        run_id = params_digest(
            {"params": self.params, "inputs": self.inputs, "sizes": sizes, "t": time.time()}
        )
        manifest = {
            "stage": self.stage,
            "tool_version": __version__,
            "run_id": run_id,
            "params": self.params,
            "params_digest": params_digest(self.params),
            "inputs": self.inputs,
            "outputs": sizes,
            "digests": digests,
            "counts": dict(counts),
            "seconds": round(time.perf_counter() - self.started, 3),
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }
        if extra:
            manifest.update(extra)
        write_json(self.stage_dir / MANIFEST, manifest)
        return run_id


def begin_stage(stage_dir: Path, stage: str, params: dict[str, Any], inputs: dict[str, str]) -> StageRun:
    """Invalidate the stage's old manifest and return a run whose `finish` writes the new one."""
    try:
        stage_dir.mkdir(parents=True, exist_ok=True)
        probe = stage_dir / ".write-probe"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as error:
        raise ArtifactError(
            f"{stage_dir}: cannot write the work directory ({error.strerror}); choose a writable --work"
        ) from error
    manifest = stage_dir / MANIFEST
    if manifest.is_dir():
        raise ArtifactError(f"{manifest}: is a directory, not a stage manifest; remove it and rerun")
    if manifest.exists() or manifest.is_symlink():
        manifest.unlink()
    return StageRun(stage_dir, stage, params, inputs, time.perf_counter())


def load_manifest(stage_dir: Path) -> dict[str, Any] | None:
    path = stage_dir / MANIFEST
    if not path.is_file():
        return None
    try:
        manifest = read_json(path)
    except ArtifactError:
        return None
    # a manifest without what every stage writes (emptied, edited) is no record of a finished stage
    if not {"stage", "run_id", "outputs", "inputs"} <= manifest.keys() or not isinstance(
        manifest["outputs"], dict
    ):
        return None
    return manifest


def stage_is_current(stage_dir: Path, params: dict[str, Any], inputs: dict[str, str]) -> bool:
    """True when the stage's manifest matches these parameters, inputs and tool version, outputs intact."""
    manifest = load_manifest(stage_dir)
    if manifest is None:
        return False
    if manifest.get("tool_version") != __version__:
        return False
    if manifest.get("params_digest") != params_digest(params) or manifest.get("inputs") != inputs:
        return False
    return damaged_output(stage_dir, manifest) is None


_DIGESTS: dict[tuple[str, int, int], str] = {}  # (path, size, mtime ns) -> digest, for files this process saw


def content_digest(path: Path) -> str:
    """SHA-1 of a file's whole content (about 1 GB/s; the 300-sweep bag's blobs take ~0.3 s), remembered for
    as long as the file's size and modification time stay the same in this process."""
    status = path.stat()
    key = (str(path.resolve()), status.st_size, status.st_mtime_ns)
    if key not in _DIGESTS:
        with open(path, "rb") as stream:
            _DIGESTS[key] = hashlib.file_digest(stream, "sha1").hexdigest()
    return _DIGESTS[key]


def damaged_output(stage_dir: Path, manifest: Mapping[str, Any]) -> str | None:
    """Why one of the stage's outputs is not what its manifest recorded (missing, resized, other content),
    or None when all are intact."""
    digests = manifest.get("digests", {})
    for name, size in manifest.get("outputs", {}).items():
        path = stage_dir / name
        if not path.is_file():
            return f"{path} is missing"
        if path.stat().st_size != size:
            return f"{path} has {path.stat().st_size} bytes, not the {size} its stage wrote"
        if name in digests and content_digest(path) != digests[name]:
            return f"{path} changed since its stage wrote it (same size, other content)"
    return None


def stage_run_id(stage_dir: Path) -> str:
    """The run id of a finished stage (what downstream stages fingerprint), or a clear error."""
    manifest = load_manifest(stage_dir)
    if manifest is None:
        raise ArtifactError(
            f"{stage_dir}: no finished '{stage_dir.name}' stage here; run `calib {stage_dir.name}` first"
        )
    damage = damaged_output(stage_dir, manifest)
    if damage:
        raise ArtifactError(f"{damage}; rerun `calib {manifest['stage']} --force` (or delete {stage_dir})")
    return str(manifest["run_id"])


LOCK_FILE = ".calib.lock"
_HELD_LOCKS: dict[str, tuple[int, int]] = {}  # resolved work dir -> (file descriptor, depth)


@contextlib.contextmanager
def work_lock(work: Path) -> Iterator[None]:
    """Hold the work directory's lock (an flock on `work/.calib.lock`) for the block; re-entrant in one process.

    Two runs writing one work directory would mix their stages (one run returning the other's calibration),
    so a second process is refused at once with an ArtifactError naming the holder's pid. A work directory
    this lock created is removed again when the block fails before writing anything into it (a bag that
    cannot be read leaves no empty `<bag>.calib` behind)."""
    import fcntl

    created = not work.exists()
    try:
        work.mkdir(parents=True, exist_ok=True)
        key = str(work.resolve())
    except OSError as error:
        raise ArtifactError(
            f"{work}: cannot create the work directory ({error.strerror}); choose a writable --work"
        ) from error
    if key in _HELD_LOCKS:
        descriptor, depth = _HELD_LOCKS[key]
        _HELD_LOCKS[key] = (descriptor, depth + 1)
        try:
            yield
        finally:
            descriptor, depth = _HELD_LOCKS[key]
            _HELD_LOCKS[key] = (descriptor, depth - 1)
        return
    path = work / LOCK_FILE
    try:
        descriptor = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as error:
        raise ArtifactError(
            f"{work}: cannot write the work directory ({error.strerror}); choose a writable --work"
        ) from error
    try:
        fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = os.pread(descriptor, 32, 0).decode(errors="replace").strip() or "unknown"
        os.close(descriptor)
        raise ArtifactError(
            f"{work}: another calib run (pid {holder}) is using this work directory; wait for it to finish "
            "or choose another --work"
        ) from None
    os.ftruncate(descriptor, 0)
    os.pwrite(descriptor, f"{os.getpid()}\n".encode(), 0)
    _HELD_LOCKS[key] = (descriptor, 1)
    failed = True
    try:
        yield
        failed = False
    finally:
        _, depth = _HELD_LOCKS[key]
        if depth <= 1:
            del _HELD_LOCKS[key]
            if failed and created:
                _remove_if_unwritten(work)
            fcntl.flock(descriptor, fcntl.LOCK_UN)
            os.close(descriptor)
        else:
            _HELD_LOCKS[key] = (descriptor, depth - 1)


def _remove_if_unwritten(work: Path) -> None:
    """Remove `work` when it holds nothing but its lock file and empty folders; otherwise leave it as it is."""
    entries = sorted(work.rglob("*"), key=lambda path: len(path.parts), reverse=True)
    if any(not path.is_dir() or path.is_symlink() for path in entries if path != work / LOCK_FILE):
        return
    with contextlib.suppress(OSError):
        (work / LOCK_FILE).unlink()
        for folder in entries:
            if folder != work / LOCK_FILE:
                folder.rmdir()
        work.rmdir()


Function = TypeVar("Function", bound=Callable[..., Any])


def holds_work_lock(function: Function) -> Function:
    """Run `function` holding the lock (`work_lock`) of its `work` argument."""
    import functools
    import inspect

    signature = inspect.signature(function)

    @functools.wraps(function)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        work = Path(signature.bind(*args, **kwargs).arguments["work"])
        with work_lock(work):
            return function(*args, **kwargs)

    return wrapper  # type: ignore[return-value]
