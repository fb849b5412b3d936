"""What a render writes and returns: figure files (PNG, and PDF without a creation date, so the
same parquet renders the same bytes) and the records of what was rendered or skipped."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from matplotlib.figure import Figure


@dataclass
class Artifact:
    """One rendered figure or table."""

    kind: str
    sweep: str
    name: str
    paths: list[Path]
    caption: str
    table_md: str | None = None


@dataclass
class Rendered:
    """What a render produced, and what was skipped and why."""

    artifacts: list[Artifact] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)  # what a reader must know of the data (data.corpus_note)

    def paths(self) -> list[Path]:
        return [p for a in self.artifacts for p in a.paths]

    def images(self) -> list[Path]:
        return [p for p in self.paths() if p.suffix == ".png"]

    def summary(self) -> str:
        lines = [f"{a.kind:13s} {a.paths[0]}  {a.caption}" for a in self.artifacts]
        lines += [f"skipped       {s}" for s in self.skipped]
        lines += [f"note          {s}" for s in self.notes]
        return "\n".join(lines) if lines else "nothing rendered"


class FigureList(list):
    """``list[Path]`` of written files, with ``skipped`` reasons and ``artifacts``."""

    skipped: list[str]
    artifacts: list[Artifact]
    notes: list[str]


def save(fig: Figure, out: Path, stem: str, tight: bool = False) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for ext in ("png", "pdf"):
        p = out / f"{stem}.{ext}"
        # no creation date in the PDF: the same parquet renders the same bytes (committed figures
        # change only when their data does)
        fig.savefig(p, dpi=120 if ext == "png" else None, bbox_inches="tight" if tight else None,
                    metadata={"CreationDate": None} if ext == "pdf" else None)
        written.append(p)
    return written
