"""Direct (Ipopt) against indirect (the paper's adjoint NCG) on the same grid."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from popocp import io
from popocp._version import __version__
from popocp.errors import SpecError
from popocp.io import file_hashes, write_directory, write_json
from popocp.optimize.registry import METHODS
from popocp.optimize.result import Result
from popocp.optimize.solve import solve
from popocp.spec.problem import STATIONARY, Problem, checked_problem

#: Relative J^ε difference below which the two methods count as having found the same optimum.
SAME_OPTIMUM_RTOL = 1e-3

#: The result directories inside a comparison's directory.
RESULTS = ("direct", "indirect")

if TYPE_CHECKING:
    from matplotlib.figure import Figure


@dataclass(frozen=True)
class Comparison:
    """Both results and their differences."""

    direct: Result
    indirect: Result

    @property
    def max_control_difference(self) -> float:
        """``max |u_direct − u_indirect|`` over all intervals and controls."""
        return float(np.max(np.abs(self.direct.controls - self.indirect.controls)))

    @property
    def relative_difference(self) -> float:
        """``(J^ε_indirect − J^ε_direct) / |J^ε_direct|``."""
        return (self.indirect.J_eps - self.direct.J_eps) / max(abs(self.direct.J_eps), 1e-300)

    @property
    def same_optimum(self) -> bool:
        """Same optimum: J^ε agrees to :data:`SAME_OPTIMUM_RTOL` and every control switches equally often,
        each switch within two control intervals of its counterpart."""
        if abs(self.relative_difference) > SAME_OPTIMUM_RTOL:
            return False
        interval = self.direct.problem.interval
        for name, times in self.direct.switching_times.items():
            others = self.indirect.switching_times[name]
            if len(times) != len(others) or any(abs(a - b) > 2 * interval for a, b in zip(times, others)):
                return False
        return True

    def verdict(self) -> str:
        """One line: same optimum, or which local optimum is better by J_fine."""
        if self.same_optimum:
            return (
                f"same optimum: J^ε differs by {100 * self.relative_difference:+.4f}% "
                f"(max |Δu| = {self.max_control_difference:.3g})"
            )
        better = "direct" if self.direct.J_fine > self.indirect.J_fine else "indirect"
        return (
            "different local optima (switching structure or J^ε differ): "
            f"J^ε differs by {100 * self.relative_difference:+.3f}%; "
            f"J_fine direct {self.direct.J_fine:.6f}, indirect {self.indirect.J_fine:.6f} ({better} is better)"
        )

    def summary(self) -> dict[str, Any]:
        """The content of ``compare.json`` but ``files`` (which :meth:`save` adds)."""
        return {
            "direct": self.direct.summary(),
            "indirect": self.indirect.summary(),
            "max_control_difference": self.max_control_difference,
            "relative_difference_J_eps": self.relative_difference,
            "same_optimum": self.same_optimum,
            "verdict": self.verdict(),
            "spec": self.direct.problem.source,
            "spec_sha256": self.direct.problem.sha256,
            "popocp_version": __version__,
        }

    def save(self, directory: str | Path, figures: bool = True) -> Path:
        """Write ``compare.json``, ``compare.png`` and the result directories ``direct/`` and ``indirect/``.

        The directory appears complete or not at all (:func:`popocp.io.write_directory`): an error or
        Ctrl-C while it is written leaves the previous one as it was. An existing comparison is replaced;
        any other non-empty directory (a result among them) is refused with a :class:`SpecError`.
        ``compare.json`` records the spec's SHA-256 and, under ``files``, that of every other file, by
        its path in the directory (``direct/summary.json``, ...).

        Parameters
        ----------
        directory
            Where the comparison goes.
        figures
            Also write ``compare.png`` and the figures of both results.

        Returns
        -------
        pathlib.Path
            ``directory``.
        """

        def write(staging: Path) -> None:
            for name in RESULTS:
                getattr(self, name).save(staging / name, figures=figures)
            if figures:
                from popocp.plotting.figures import save_figure

                save_figure(self.plot(), staging / "compare.png")
            write_json(staging / "compare.json", {**self.summary(), "files": _file_hashes(staging)})

        replaceable(Path(directory))
        return write_directory(Path(directory), "compare.json", write)

    def table(self) -> str:
        """Side-by-side table (Markdown)."""
        d, i = self.direct, self.indirect
        rows = [
            ("method", f"direct ({d.transcription})", f"indirect ({i.transcription})"),
            ("J", f"{d.J:.6f}", f"{i.J:.6f}"),
            ("J^ε", f"{d.J_eps:.6f}", f"{i.J_eps:.6f}"),
            (f"J_fine ({d.fine_cells} cells)", f"{d.J_fine:.6f}", f"{i.J_fine:.6f}"),
            ("iterations", str(d.iterations), str(i.iterations)),
            ("wall time [s]", f"{d.wall_time_s:.1f}", f"{i.wall_time_s:.1f}"),
            ("status", d.status, i.status),
            ("winning start", d.starts[d.winner].label, i.starts[i.winner].label),
        ]
        for name in d.switching_times:
            rows.append((f"switches {name} [h]", _times(d.switching_times[name]), _times(i.switching_times[name])))
        lines = [f"| {a} | {b} | {c} |" for a, b, c in rows]
        lines.insert(1, "|---|---|---|")
        lines += ["", f"max |u_direct − u_indirect| = {self.max_control_difference:.4g}", self.verdict()]
        return "\n".join(lines)

    def plot(self) -> Figure:
        """Both controls overlaid, and the indirect cost history (like the paper's Fig. 2).

        Drawn by :func:`popocp.plotting.compare.plot_comparison`.
        """
        from popocp.plotting.compare import plot_comparison

        return plot_comparison(self)


def _file_hashes(directory: Path) -> dict[str, str]:
    """SHA-256 of every file of a comparison's ``directory`` and of its ``direct/`` and ``indirect/``, by path."""
    hashes = file_hashes(directory)
    for result in RESULTS:
        hashes.update({f"{result}/{name}": digest for name, digest in file_hashes(directory / result).items()})
    return hashes


def replaceable(directory: Path) -> bool:
    """Whether ``directory`` is a comparison to be replaced; refuse anything else but nothing.

    As :func:`popocp.io.replaceable` with ``compare.json``, and for a comparison also its ``direct/`` and
    ``indirect/`` with ``summary.json``: a read-only one would be left behind, half removed, after the new
    comparison had been renamed into place. :meth:`Comparison.save` asks this before it writes; the command asks
    it before the solves too.

    Raises
    ------
    SpecError
        If ``directory``, or a result directory inside a comparison, is in the way or may not be written.
    """
    if not io.replaceable(directory, "compare.json"):
        return False
    for result in RESULTS:
        io.replaceable(directory / result, "summary.json")
    return True


def _times(values: list[float]) -> str:
    return ", ".join(f"{t:.3f}" for t in values) or "none"


def compare(problem: Problem, announce: Callable[[str], None] | None = None) -> Comparison:
    """Solve by every registered method (direct and indirect) with the same grid, starts and settings.

    Parameters
    ----------
    problem
        From :func:`popocp.load`.
    announce
        Called with a one-line message before each start (the CLI prints them).

    Returns
    -------
    Comparison

    Raises
    ------
    TypeError
        If ``problem`` is not a :class:`~popocp.Problem` (a Result: give its ``problem``).
    SpecError
        For a ``horizon: stationary`` design, which only the direct method solves, before either solve.
    """
    problem = checked_problem(problem, "compare()")
    if problem.stationary:
        raise SpecError(
            f"compare solves by both methods ({', '.join(METHODS)}); horizon: {STATIONARY} has the direct "
            "one only (popocp solve)",
            source=problem.source,
            path="horizon",
        )
    return Comparison(**{method: solve(problem, method, announce=announce) for method in METHODS})
