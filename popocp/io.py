"""Result files: atomic writes (text, JSON, npz) and the controls CSV."""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import stat
import tempfile
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from popocp.errors import QUOTE_LENGTH, SpecError, shorten
from popocp.spec.limits import MAX_CSV_BYTES, MAX_RESULT_FILE_BYTES

if TYPE_CHECKING:
    from popocp.spec.problem import Problem


def read_error(error: OSError | ValueError) -> str:
    """One-line reason why a file could not be read as text."""
    if isinstance(error, UnicodeDecodeError):
        return f"not UTF-8 text (byte {error.start})"
    return (error.strerror if isinstance(error, OSError) else None) or str(error).splitlines()[0]


def read_bounded(path: str | Path, limit: int, what: str) -> bytes:
    """The bytes of a regular file of at most ``limit`` bytes (never a device, a FIFO or a directory).

    Raises
    ------
    SpecError
        ``FILE: cannot read <what>: <why>`` if the file cannot be opened, is not
        a regular file or is larger than ``limit``.
    """
    source = str(path)
    try:  # non-blocking: opening a FIFO for reading would wait for a writer
        with os.fdopen(os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0)), "rb") as handle:
            if not stat.S_ISREG(os.fstat(handle.fileno()).st_mode):
                raise SpecError(f"cannot read {what}: not a regular file", source=source)
            data = handle.read(limit + 1)
    except SpecError:  # not a regular file (a ValueError, which the next clause would wrap again)
        raise
    except (OSError, ValueError) as error:  # ValueError: a NUL in the path
        raise SpecError(f"cannot read {what}: {read_error(error)}", source=source) from None
    if len(data) > limit:
        raise SpecError(f"cannot read {what}: larger than {limit:,} bytes (the limit)", source=source)
    return data


def read_text(path: str | Path, limit: int, what: str) -> str:
    """A UTF-8 text file (a leading byte-order mark is dropped) read with :func:`read_bounded`.

    Raises
    ------
    SpecError
        As :func:`read_bounded`, or if the file is not UTF-8.
    """
    try:
        return read_bounded(path, limit, what).decode("utf-8-sig")
    except UnicodeDecodeError as error:
        raise SpecError(f"cannot read {what}: {read_error(error)}", source=str(path)) from None


def read_json(path: Path, what: str) -> Any:
    """A JSON file of at most :data:`~popocp.spec.limits.MAX_RESULT_FILE_BYTES` bytes read with :func:`read_bounded`.

    Raises
    ------
    SpecError
        As :func:`read_bounded`, or ``FILE: not valid JSON: <why>``.
    """
    data = read_bounded(path, MAX_RESULT_FILE_BYTES, what)
    try:
        return json.loads(data)
    except ValueError as error:
        raise SpecError(f"not valid JSON: {str(error).splitlines()[0]}", source=str(path)) from None


def write_atomic(path: Path, data: bytes | str) -> None:
    """Write a file so that readers see either the old or the complete new content.

    Raises
    ------
    SpecError
        ``FILE: cannot write: <why>`` (e.g. a full disk, no permission, or a
        parent that is a file), with the file's name.
    """
    path = Path(path)
    payload = data.encode() if isinstance(data, str) else data
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        with os.fdopen(fd, "wb") as handle:
            handle.write(payload)
            handle.flush()
            os.fsync(handle.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600; give the file the usual mode
        os.replace(tmp, path)
    except BaseException as error:
        if tmp is not None:
            Path(tmp).unlink(missing_ok=True)
        if isinstance(error, OSError):
            raise write_error(path, error) from None
        raise


def write_directory(directory: Path, marker: str, write: Callable[[Path], None]) -> Path:
    """Write a result directory so that all of its files appear at once, or none.

    ``write(staging)`` writes every file into a temporary sibling directory, which is then renamed to
    ``directory``. An existing directory that holds a popocp ``marker`` file (a JSON object with
    ``popocp_version``: a result of the same kind) is replaced with everything in it; an empty one is
    replaced; any other is left alone and refused.

    Returns
    -------
    pathlib.Path
        ``directory``.

    Raises
    ------
    SpecError
        If ``directory`` is a file or a directory that is not such a result, or cannot be written.
    """
    replace = replaceable(directory, marker)
    try:
        directory.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(dir=directory.parent, prefix=f".{directory.name}.", suffix=".tmp"))
    except OSError as error:
        raise write_error(directory, error) from None
    try:
        write(staging)
        umask = os.umask(0)
        os.umask(umask)
        try:
            os.chmod(staging, 0o777 & ~umask)  # mkdtemp creates 0700; give the directory the usual mode
            if replace:
                old = Path(tempfile.mkdtemp(dir=directory.parent, prefix=f".{directory.name}.", suffix=".old"))
                os.replace(directory, old)
                os.replace(staging, directory)
                shutil.rmtree(old)
            else:
                os.replace(staging, directory)  # replaces an empty directory
        except OSError as error:
            raise write_error(directory, error) from None
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return directory


def replaceable(directory: Path, marker: str) -> bool:
    """Whether ``directory`` is an existing result directory (to be replaced); refuse anything else but nothing.

    :func:`write_directory` asks this before it writes; a command asks it before the work that fills the
    directory too, so that a directory in the way is an error at once, not after a long solve.

    Raises
    ------
    SpecError
        If ``directory`` is a file, a symbolic link, the current directory or one that holds it (it cannot be
        renamed), cannot be read, is a non-empty directory without the ``marker`` of a popocp result, or is
        a result that this process may not write (it would be replaced, but could not be removed).
    """
    try:
        refuse_symlink(directory)
        if not directory.exists():
            return False
        if not directory.is_dir():
            raise SpecError("cannot write: exists and is not a directory", source=str(directory))
        if Path.cwd().is_relative_to(directory.resolve()):
            raise SpecError(
                "cannot write: is the current directory or holds it, which cannot be replaced; choose another -o",
                source=str(directory),
            )
        if not any(directory.iterdir()):
            return False
    except OSError as error:
        raise write_error(directory, error) from None
    if read_output(directory, marker) is None:
        raise in_the_way(directory, marker)
    if not os.access(directory, os.W_OK | os.X_OK):  # its files could not be removed once the new one is in place
        raise SpecError(
            "cannot write: the result in the way is read-only (no write permission); choose another -o or make "
            "it writable",
            source=str(directory),
        )
    return True


def refuse_symlink(path: Path) -> None:
    """Refuse to write to ``path`` if it is a symbolic link: what it names is elsewhere, not what the user named.

    Raises
    ------
    SpecError
        ``PATH: cannot write: is a symbolic link; name the directory itself``.
    """
    if path.is_symlink():
        raise SpecError("cannot write: is a symbolic link; name the directory itself", source=str(path))


def refuse_links_inside(directory: Path) -> None:
    """Refuse an output ``directory`` that holds a symbolic link at any depth: a write there would follow it out.

    The links themselves are not followed (nor are the directories they name searched).

    Raises
    ------
    SpecError
        ``LINK: cannot write: is a symbolic link inside the output directory; ...`` for the first link found.
    """
    for root, directories, files in os.walk(directory):
        for name in sorted((*directories, *files)):
            path = Path(root, name)
            if path.is_symlink():
                raise SpecError(
                    "cannot write: is a symbolic link inside the output directory, which popocp does not write "
                    "through; remove it or choose another -o",
                    source=str(path),
                )


#: The file that marks each kind of popocp output directory (a JSON object with ``popocp_version``), and the
#: kind's name in messages.
OUTPUT_KINDS = {
    "summary.json": "result",
    "closed_loop.json": "closed-loop study",
    "sweep.json": "sweep",
    "compare.json": "comparison",
    "platoon.json": "platoon run",
    "convergence.json": "convergence study",
}


def read_output(directory: Path, marker: str) -> dict[str, Any] | None:
    """The marker file ``directory / marker`` of a popocp output, a JSON object with ``popocp_version``; None if
    the directory has no such file."""
    try:
        found = json.loads(read_bounded(directory / marker, MAX_RESULT_FILE_BYTES, marker))
    except (SpecError, ValueError):
        return None
    return found if isinstance(found, dict) and "popocp_version" in found else None


def output_kind(directory: Path) -> str | None:
    """The marker (a key of :data:`OUTPUT_KINDS`) of the popocp output that ``directory`` is, if it is one."""
    return next((marker for marker in OUTPUT_KINDS if read_output(directory, marker) is not None), None)


def in_the_way(directory: Path, marker: str) -> SpecError:
    """The error for a non-empty ``directory`` that is not a popocp output of the kind of ``marker``
    (:data:`OUTPUT_KINDS`); it names the other kind of popocp output that the directory is, if it is one."""
    wanted = OUTPUT_KINDS[marker]
    other = output_kind(directory)
    what = (
        f"a popocp {OUTPUT_KINDS[other]} ({other}), not a {wanted} ({marker}),"
        if other
        else f"a directory that is not a popocp {wanted} (no {marker} of one)"
    )
    return SpecError(f"cannot write: {what} is in the way; choose another -o or remove it", source=str(directory))


def file_hashes(directory: Path) -> dict[str, str]:
    """SHA-256 of every file in ``directory``, by name."""
    return {
        path.name: hashlib.sha256(path.read_bytes()).hexdigest()
        for path in sorted(directory.iterdir())
        if path.is_file()
    }


#: The key under which a sealed JSON file records the SHA-256 of its other keys (:func:`sealed`).
SEAL_KEY = "content_sha256"


def content_hash(data: Mapping[str, Any]) -> str:
    """SHA-256 of ``data`` without :data:`SEAL_KEY`, as canonical JSON (sorted keys, no spaces).

    The same for the mapping written and the one read back from the file: the numbers are taken as JSON
    gives them back (a float's shortest repr reads back as the same float).
    """
    plain = json.loads(json.dumps({k: v for k, v in data.items() if k != SEAL_KEY}, default=_json_default))
    text = json.dumps(plain, sort_keys=True, separators=(",", ":"), ensure_ascii=False)
    return hashlib.sha256(text.encode()).hexdigest()


def sealed(data: Mapping[str, Any]) -> dict[str, Any]:
    """``data`` with its :func:`content_hash` under :data:`SEAL_KEY`, so that a reader sees a hand edit."""
    return {**data, SEAL_KEY: content_hash(data)}


def check_seal(data: Mapping[str, Any], path: Path) -> None:
    """Refuse the content of a sealed JSON file whose values are not those it was written with.

    Raises
    ------
    SpecError
        ``FILE: changed after popocp wrote it (...)``, or, without :data:`SEAL_KEY`, that it predates the seal.
    """
    if SEAL_KEY not in data:
        raise SpecError(f"has no {SEAL_KEY}: written by an earlier popocp; run it again", source=str(path))
    if data[SEAL_KEY] != content_hash(data):
        raise SpecError(f"changed after popocp wrote it: its values do not match its {SEAL_KEY}", source=str(path))


def write_error(path: Path, error: OSError) -> SpecError:
    """``FILE: cannot write: <why>`` for an OSError met while writing ``path`` (which the error may not name)."""
    return SpecError(f"cannot write: {error.strerror or error}", source=str(path))


def write_json(path: Path, data: Mapping[str, Any]) -> None:
    """Atomically write ``data`` as indented JSON."""
    write_atomic(path, json.dumps(data, indent=2, default=_json_default) + "\n")


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"cannot serialise {type(value).__name__}")


def write_npz(path: Path, **arrays: np.ndarray) -> None:
    """Atomically write a compressed ``.npz`` file."""
    import io as _io

    buffer = _io.BytesIO()
    np.savez_compressed(buffer, **arrays)  # type: ignore[arg-type]  # numpy's stub: a keyword might be allow_pickle
    write_atomic(path, buffer.getvalue())


#: A line that looks like a CSV header: comma-separated names (only such a header is quoted in a message).
_CSV_HEADER = re.compile(r"\s*[A-Za-z_][A-Za-z0-9_@]*\s*(,\s*[A-Za-z_][A-Za-z0-9_@]*\s*)*")


#: The first two columns of a controls CSV (:func:`write_controls_csv`); no control may take their names.
CSV_TIME_COLUMNS = ("t_start", "t_end")


def write_controls_csv(path: Path, names: tuple[str, ...], horizon: float, controls: np.ndarray) -> None:
    """Write ``t_start,t_end,<names>``, one row per control interval."""
    intervals = controls.shape[0]
    edges = np.linspace(0.0, horizon, intervals + 1)
    rows = [",".join((*CSV_TIME_COLUMNS, *names))]
    for k in range(intervals):
        rows.append(",".join([f"{edges[k]:.12g}", f"{edges[k + 1]:.12g}", *(f"{v:.17g}" for v in controls[k])]))
    write_atomic(path, "\n".join(rows) + "\n")


def read_controls_csv(
    path: Path,
    names: tuple[str, ...],
    horizon: float,
    intervals: int,
    bounds: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """Read a controls CSV written by :func:`write_controls_csv` (or by hand).

    The file must be a regular UTF-8 file (a byte-order mark is allowed) of at
    most :data:`~popocp.spec.limits.MAX_CSV_BYTES` bytes. The header must be
    ``t_start,t_end`` followed by the spec's control names (any order). Rows
    must tile ``[0, horizon]`` into the spec's intervals. With ``bounds =
    (lower, upper)`` every value must lie inside them. Messages never quote the
    file beyond a short header line.

    Raises
    ------
    SpecError
        Naming the file and line for any mismatch.
    """
    source = str(path)
    numbered = [
        (number, line)
        for number, line in enumerate(read_text(path, MAX_CSV_BYTES, "controls file").splitlines(), start=1)
        if line.strip()
    ]  # the file's own line numbers, blank lines skipped
    if not numbered:
        raise SpecError("controls file is empty", source=source)
    (header_line, _), *_ = numbered
    numbers, lines = [n for n, _ in numbered], [line for _, line in numbered]
    header = [h.strip() for h in lines[0].split(",")]
    if tuple(header[:2]) != CSV_TIME_COLUMNS or sorted(header[2:]) != sorted(names):
        wanted = shorten(f"t_start,t_end,{','.join(names)}")
        if _CSV_HEADER.fullmatch(lines[0]) and len(lines[0]) <= QUOTE_LENGTH:
            raise SpecError(f"header must be {wanted} (got {','.join(header)})", source=source, line=header_line)
        raise SpecError(
            f"the first line is not a controls header (it must be {wanted})", source=source, line=header_line
        )
    columns = [2 + header[2:].index(name) for name in names]
    if len(lines) - 1 != intervals:
        raise SpecError(f"has {len(lines) - 1} rows, the problem has {intervals} intervals", source=source)
    edges = np.linspace(0.0, horizon, intervals + 1)
    out = np.empty((intervals, len(names)))
    for k, line in enumerate(lines[1:]):
        fields = line.split(",")
        try:
            values = [float(f) for f in fields]
        except ValueError:
            raise SpecError("non-numeric value", source=source, line=numbers[k + 1]) from None
        if len(values) != len(header):
            raise SpecError(f"expected {len(header)} values, got {len(values)}", source=source, line=numbers[k + 1])
        if not np.allclose(values[:2], edges[k : k + 2], atol=1e-9 * max(horizon, 1.0)):
            raise SpecError(
                f"interval [{values[0]}, {values[1]}] does not match [{edges[k]:.6g}, {edges[k + 1]:.6g}]",
                source=source,
                line=numbers[k + 1],
            )
        out[k] = [values[c] for c in columns]
    if not np.all(np.isfinite(out)):
        k, c = np.argwhere(~np.isfinite(out))[0]
        raise SpecError(f"controls must be finite ({names[c]} = {out[k, c]:g})", source=source, line=numbers[k + 1])
    if bounds is not None:
        outside = (out < bounds[0]) | (out > bounds[1])
        if np.any(outside):
            k, c = np.argwhere(outside)[0]
            raise SpecError(
                f"{names[c]} = {out[k, c]:g} is outside its bounds [{bounds[0][c]:g}, {bounds[1][c]:g}]",
                source=source,
                line=numbers[k + 1],
            )
    return out


def read_controls(path: str | Path, problem: Problem) -> np.ndarray:
    """Read a controls CSV for ``problem``: its control names, intervals, and values inside the bounds.

    Parameters
    ----------
    path
        A file written by :meth:`popocp.Result.save` (``controls.csv``) or by hand.
    problem
        The problem the controls are for.

    Returns
    -------
    numpy.ndarray
        ``(K, C)`` controls.

    Raises
    ------
    TypeError
        If ``problem`` is not a :class:`~popocp.Problem`.
    SpecError
        Naming the file and line of the first mismatch.
    """
    from popocp.spec.problem import checked_problem  # the problem module imports this one

    problem = checked_problem(problem, "read_controls(path, problem)")
    return read_controls_csv(
        Path(path),
        problem.control_names,
        problem.horizon,
        problem.intervals,
        (problem.model.control_lower, problem.model.control_upper),
    )
