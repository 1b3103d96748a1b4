"""Line-numbered text files, the one way trustloc reads them: every reader of a plain-text
format (camera lists, results files, COLMAP text models, Cambridge splits, NVM models, InLoc
alignments, 7-Scenes lists) goes through `numbered_lines`, so every error names the file and
the line (`path:number: what is wrong`), with the error class the caller's format raises."""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import DataError


@dataclass(frozen=True)
class Line:
    """One line of a text file: where it is, its text stripped, and its fields."""

    path: Path
    number: int  # counting from 1, as editors do
    text: str

    @property
    def where(self) -> str:
        return f"{self.path}:{self.number}"

    @property
    def tokens(self) -> list[str]:
        return self.text.split()

    def fault(self, message: str, error: type[Exception] = DataError) -> Exception:
        """`error("path:number: message")`, to raise."""
        return error(f"{self.where}: {message}")


def read_text(path: str | os.PathLike, what: str, error: type[Exception] = DataError,
              errors: str = "strict") -> str:
    """The file's UTF-8 text; a missing or unreadable file (or, with errors="strict", one
    that is not UTF-8) raises `error` naming the file and `what` it should hold."""
    path = Path(path)
    try:
        return path.read_text(encoding="utf-8", errors=errors)
    except FileNotFoundError:
        raise error(f"{path}: {what} is missing") from None
    except (OSError, UnicodeDecodeError) as err:
        raise error(f"{path}: cannot read {what}: {err}") from None


def numbered_lines(path: str | os.PathLike, what: str, error: type[Exception] = DataError, *,
                   skip: int = 0, comments: bool = True, blank: bool = False,
                   errors: str = "strict") -> Iterator[Line]:
    """The lines of a text file after the first `skip`, numbered from 1, stripped; lines
    starting with '#' are dropped when `comments`, empty lines unless `blank`."""
    path = Path(path)
    text = read_text(path, what, error, errors)
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if number <= skip or (comments and line.startswith("#")) or (not line and not blank):
            continue
        yield Line(path, number, line)


def all_lines(path: str | os.PathLike, what: str, error: type[Exception] = DataError,
              errors: str = "strict") -> list[Line]:
    """Every line, blank and comment lines included, for formats that count lines
    (NVM's camera count, InLoc's matrix on lines 8–11)."""
    return list(numbered_lines(path, what, error, comments=False, blank=True, errors=errors))


def parse_floats(tokens: list[str], where: str, what: str,
                 error: type[Exception] = DataError) -> np.ndarray:
    """`tokens` as finite floats; anything else raises `error` at `where`."""
    try:
        values = np.array([float(v) for v in tokens], dtype=float)
    except ValueError:
        raise error(f"{where}: {what} must be numbers, got {' '.join(tokens)!r}") from None
    if not np.all(np.isfinite(values)):
        raise error(f"{where}: {what} must be finite, got {' '.join(tokens)!r}")
    return values


class UniqueNames:
    """Names seen so far in a file, each with the line it came on: a name listed again is an
    error naming both lines."""

    def __init__(self, error: type[Exception] = DataError) -> None:
        self.error = error
        self.first: dict[str, int] = {}

    def add(self, name: str, line: Line) -> None:
        if name in self.first:
            raise line.fault(f"{name} is listed again (first on line {self.first[name]})",
                             self.error)
        self.first[name] = line.number
