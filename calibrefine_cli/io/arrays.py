"""Row-wise array files: `.npy` arrays written a few rows at a time and read a few rows at a time.

The detect stage's crops and point samples grow with the bag (about 110 kB per frame at 20 objects), so
they are streamed to disk as they are made (`NpyRowWriter`) and read back by rows (`NpyRows`) with
positional reads, never loaded whole and never memory-mapped: a long bag then costs the same memory as a
short one, and the operating system's page cache (not the process) holds what was read. The files are
standard NumPy `.npy` (version 1.0), so `np.load` opens them too.
"""

from __future__ import annotations

import os
import tempfile
import weakref
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from calibrefine_cli.errors import ArtifactError
from calibrefine_cli.io.artifacts import file_mode

_MAGIC = b"\x93NUMPY\x01\x00"
_HEADER_BYTES = 128  # magic, length and dict, space-padded: room for any row count up to 10**15
_MAX_RUN_BYTES = 32 << 20  # one positional read at most


class Rows(Protocol):
    """An (N, ...) array that can be read by rows: `rows[index]` with an int, a slice or an index array."""

    @property
    def shape(self) -> tuple[int, ...]: ...

    @property
    def dtype(self) -> np.dtype[Any]: ...

    def __len__(self) -> int: ...

    def __getitem__(self, index: Any) -> np.ndarray: ...


class RowSink(Rows, Protocol):
    """Rows that can also be appended to."""

    def append(self, rows: np.ndarray) -> None: ...


def _header(dtype: np.dtype[Any], shape: tuple[int, ...]) -> bytes:
    """The 128-byte `.npy` 1.0 header of a C-ordered array of `dtype` and `shape`."""
    text = repr({"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False, "shape": shape})
    body = text.encode("latin1")
    room = _HEADER_BYTES - len(_MAGIC) - 2 - 1
    if len(body) > room:
        raise ValueError(f"row shape {shape[1:]} too long for a {_HEADER_BYTES}-byte .npy header")
    body = body.ljust(room) + b"\n"
    return _MAGIC + len(body).to_bytes(2, "little") + body


class PositionalFile:
    """A file opened for positional reads (os.pread: no shared offset, safe across threads); closed when the
    object is collected."""

    def __init__(self, path: Path | None = None, descriptor: int | None = None) -> None:
        """Open `path` read-only, or take over an open `descriptor`."""
        if descriptor is None:
            if path is None:
                raise ValueError("PositionalFile needs a path or a descriptor")
            descriptor = os.open(path, os.O_RDONLY)
        self.descriptor = descriptor
        self._closer = weakref.finalize(self, os.close, self.descriptor)

    def read(self, start: int, size: int) -> bytes:
        """`size` bytes from byte `start` (fewer only at the end of the file)."""
        chunks, done = [], 0
        while done < size:
            chunk = os.pread(self.descriptor, size - done, start + done)
            if not chunk:
                break
            chunks.append(chunk)
            done += len(chunk)
        return chunks[0] if len(chunks) == 1 else b"".join(chunks)

    def size(self) -> int:
        return os.fstat(self.descriptor).st_size

    def close(self) -> None:
        self._closer()


def _contiguous_runs(indices: np.ndarray) -> list[tuple[int, int]]:
    """(first, stop) runs of consecutive values of sorted unique `indices`."""
    if len(indices) == 0:
        return []
    breaks = np.flatnonzero(np.diff(indices) != 1) + 1
    starts = np.concatenate([[0], breaks])
    stops = np.concatenate([breaks, [len(indices)]])
    return [(int(indices[a]), int(indices[b - 1]) + 1) for a, b in zip(starts, stops, strict=True)]


class _RowReader:
    """Rows of a C-ordered array stored from byte `offset` of a file, read on demand."""

    def __init__(
        self, source: PositionalFile, name: Path, offset: int, dtype: np.dtype[Any], shape: tuple[int, ...]
    ) -> None:
        self._source, self._name, self._offset = source, name, offset
        self._dtype = np.dtype(dtype)
        self._shape = shape
        self._row_bytes = int(np.prod(shape[1:], dtype=np.int64)) * self._dtype.itemsize

    @property
    def shape(self) -> tuple[int, ...]:
        return self._shape

    @property
    def dtype(self) -> np.dtype[Any]:
        return self._dtype

    def __len__(self) -> int:
        return self._shape[0]

    def _read_span(self, first: int, stop: int) -> np.ndarray:
        size = (stop - first) * self._row_bytes
        data = self._source.read(self._offset + first * self._row_bytes, size)
        if len(data) < size:
            raise ArtifactError(
                f"{self._name}: shorter than its {self._shape[0]} rows; the file was truncated: rerun its stage with --force"
            )
        return np.frombuffer(data, self._dtype).reshape((stop - first, *self._shape[1:]))

    def _read_sorted(self, unique: np.ndarray) -> np.ndarray:
        out = np.empty((len(unique), *self._shape[1:]), self._dtype)
        done = 0
        rows_per_read = max(1, _MAX_RUN_BYTES // max(self._row_bytes, 1))
        for first, stop in _contiguous_runs(unique):
            for start in range(first, stop, rows_per_read):
                end = min(stop, start + rows_per_read)
                out[done : done + end - start] = self._read_span(start, end)
                done += end - start
        return out

    def __getitem__(self, index: Any) -> np.ndarray:
        """A new (writable) array: `index` an int, a slice, an int array or a boolean mask of length N."""
        count = self._shape[0]
        if isinstance(index, (int, np.integer)):
            row = int(index) + count if index < 0 else int(index)
            if not 0 <= row < count:
                raise IndexError(f"row {index} out of range for {count} rows")
            return self._read_sorted(np.array([row]))[0]
        if isinstance(index, slice):
            rows = np.arange(count)[index]
        else:
            rows = np.asarray(index)
            if rows.dtype == bool:
                if rows.shape != (count,):
                    raise IndexError(f"boolean index of shape {rows.shape} for {count} rows")
                rows = np.flatnonzero(rows)
            rows = rows.astype(np.int64, copy=False)
            rows = np.where(rows < 0, rows + count, rows)
            if len(rows) and (rows.min() < 0 or rows.max() >= count):
                raise IndexError(f"row index out of range for {count} rows")
        unique, inverse = np.unique(rows, return_inverse=True)
        values = self._read_sorted(unique)
        if len(unique) == len(rows) and np.array_equal(unique, rows):
            return values
        return values[inverse.reshape(-1)]


class NpyRows(_RowReader):
    """The rows of a `.npy` file, read on demand (`rows[index]`)."""

    def __init__(self, path: Path) -> None:
        if not path.is_file():
            raise ArtifactError(f"{path}: missing; run the stage that writes it first")
        try:
            with open(path, "rb") as stream:
                version = np.lib.format.read_magic(stream)
                reader = (
                    np.lib.format.read_array_header_1_0
                    if version == (1, 0)
                    else np.lib.format.read_array_header_2_0
                )
                shape, fortran_order, dtype = reader(stream)
                offset = stream.tell()
        except (ValueError, OSError) as error:
            raise ArtifactError(
                f"{path}: not a readable .npy file ({error}); rerun its stage with --force"
            ) from error
        if fortran_order or dtype.hasobject or not shape:
            raise ArtifactError(f"{path}: not a C-ordered array of rows; rerun its stage with --force")
        row_bytes = int(np.prod(shape[1:], dtype=np.int64)) * dtype.itemsize
        if path.stat().st_size < offset + shape[0] * row_bytes:
            raise ArtifactError(
                f"{path}: shorter than its {shape[0]} rows; the file was truncated: rerun its stage with --force"
            )
        super().__init__(PositionalFile(path), path, offset, dtype, tuple(shape))


class MemoryRows:
    """Rows appended in memory (the default sink of the detect loop when no file is given)."""

    def __init__(self, row_shape: Sequence[int], dtype: Any) -> None:
        self._row_shape, self._dtype = tuple(row_shape), np.dtype(dtype)
        self._chunks: list[np.ndarray] = []
        self._whole: np.ndarray | None = None

    def append(self, rows: np.ndarray) -> None:
        """Add (n, *row_shape) rows."""
        self._chunks.append(np.asarray(rows, self._dtype).reshape((-1, *self._row_shape)))
        self._whole = None

    def array(self) -> np.ndarray:
        """(N, *row_shape) every row appended so far."""
        if self._whole is None:
            self._whole = (
                np.concatenate(self._chunks) if self._chunks else np.zeros((0, *self._row_shape), self._dtype)
            )
            self._chunks = [self._whole]
        return self._whole

    @property
    def shape(self) -> tuple[int, ...]:
        return (len(self), *self._row_shape)

    @property
    def dtype(self) -> np.dtype[Any]:
        return self._dtype

    def __len__(self) -> int:
        return sum(len(chunk) for chunk in self._chunks)

    def __getitem__(self, index: Any) -> np.ndarray:
        return np.array(self.array()[index])


class NpyRowWriter:
    """Rows appended straight to a temporary `.npy` file beside `path` and readable while it is written;
    `commit` writes the row count into the header and renames the file onto `path` (an unfinished writer
    leaves no file at `path`). Use as a context manager: leaving the block without `commit` discards it."""

    def __init__(self, path: Path, row_shape: Sequence[int], dtype: Any) -> None:
        self.path = path
        self._row_shape, self._dtype = tuple(int(n) for n in row_shape), np.dtype(dtype)
        self._mode = file_mode(False)
        path.parent.mkdir(parents=True, exist_ok=True)
        descriptor, temporary = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        self._temporary = Path(temporary)
        self._file = PositionalFile(descriptor=descriptor)
        self._count = 0
        self._reader = _RowReader(self._file, path, _HEADER_BYTES, self._dtype, (0, *self._row_shape))
        try:
            self._write(_header(self._dtype, (0, *self._row_shape)), 0)
        except OSError:
            self.discard()
            raise

    def append(self, rows: np.ndarray) -> None:
        """Add (n, *row_shape) rows at the end of the file."""
        block = np.ascontiguousarray(np.asarray(rows, self._dtype).reshape((-1, *self._row_shape)))
        if not len(block):
            return
        end = _HEADER_BYTES + self._count * self._reader._row_bytes
        view = block.data.cast("B")
        while len(view):
            written = self._write(view, end)
            view, end = view[written:], end + written
        self._count += len(block)
        self._reader._shape = (self._count, *self._row_shape)

    def _write(self, data: Any, offset: int) -> int:
        """os.pwrite, with an error that names the file the user knows (a full disk, a lost mount)."""
        try:
            return os.pwrite(self._file.descriptor, data, offset)
        except OSError as error:
            raise OSError(error.errno, error.strerror, str(self.path)) from error

    @property
    def shape(self) -> tuple[int, ...]:
        return self._reader.shape

    @property
    def dtype(self) -> np.dtype[Any]:
        return self._dtype

    def __len__(self) -> int:
        return self._count

    def __getitem__(self, index: Any) -> np.ndarray:
        return self._reader[index]

    def commit(self) -> None:
        """Finish the file: the header gets the row count, the file its final name and the umask's mode."""
        self._write(_header(self._dtype, (self._count, *self._row_shape)), 0)
        self._file.close()
        os.chmod(self._temporary, self._mode)
        os.replace(self._temporary, self.path)

    def discard(self) -> None:
        self._file.close()
        if self._temporary.exists():
            self._temporary.unlink()

    def __enter__(self) -> NpyRowWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        if self._temporary.exists():
            self.discard()
