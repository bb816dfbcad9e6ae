"""OpenSim's tab-separated time-series files (.mot, .sto) without OpenSim.

A header of `key=value` lines (and a free name line) ends with `endheader`; then one line of
column labels, `time` first, and the rows. `inDegrees=yes|no` says whether rotational columns are
in degrees. The older (version 1) header also carries nRows/nColumns; both are read.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np


class MotFormatError(ValueError):
    """A file that is not an OpenSim .mot/.sto table (message names the file and line)."""


@dataclass
class MotTable:
    path: str
    labels: list[str]  # column labels, labels[0] == "time"
    data: np.ndarray  # (T, len(labels))
    header: dict[str, str] = field(default_factory=dict)

    @property
    def time(self) -> np.ndarray:
        return self.data[:, 0]

    @property
    def in_degrees(self) -> bool | None:
        v = self.header.get("inDegrees")
        return None if v is None else v.strip().lower() in ("yes", "true", "1")

    def has(self, label: str) -> bool:
        return label in self.labels

    def col(self, label: str) -> np.ndarray:
        try:
            return self.data[:, self.labels.index(label)]
        except ValueError:
            raise KeyError(f"{self.path}: no column {label!r}") from None


def read_mot(path: str | os.PathLike) -> MotTable:
    path = os.fspath(path)
    with open(path, encoding="utf-8", errors="strict") as fh:
        lines = fh.read().splitlines()
    header: dict[str, str] = {}
    end = None
    for i, line in enumerate(lines):
        s = line.strip()
        if s.lower() == "endheader":
            end = i
            break
        if "=" in s:
            k, v = s.split("=", 1)
            header[k.strip()] = v.strip()
        elif s and "name" not in header:
            header["name"] = s
    if end is None:
        raise MotFormatError(f"{path}: no 'endheader' line; expected an OpenSim .mot/.sto file")
    k = end + 1
    while k < len(lines) and not lines[k].strip():
        k += 1
    if k >= len(lines):
        raise MotFormatError(f"{path}:{end + 1}: no column labels after 'endheader'")
    labels = lines[k].split("\t") if "\t" in lines[k] else lines[k].split()
    labels = [x.strip() for x in labels if x.strip()]
    if not labels or labels[0].lower() != "time":
        raise MotFormatError(f"{path}:{k + 1}: first column is {labels[:1]!r}; expected 'time'")
    rows = []
    for j in range(k + 1, len(lines)):
        s = lines[j].split()
        if not s:
            continue
        if len(s) != len(labels):
            raise MotFormatError(f"{path}:{j + 1}: {len(s)} values; expected {len(labels)} (one per label)")
        try:
            rows.append([float(v) for v in s])
        except ValueError as e:
            raise MotFormatError(f"{path}:{j + 1}: {e}") from None
    if not rows:
        raise MotFormatError(f"{path}: no data rows")
    return MotTable(path=path, labels=labels, data=np.asarray(rows, dtype=float), header=header)


def write_mot(path: str | os.PathLike, labels: list[str], data: np.ndarray, *, in_degrees: bool = True,
              name: str = "deficit") -> None:
    """Write a table as an OpenSim .mot (version 1 header)."""
    data = np.asarray(data, dtype=float)
    if data.ndim != 2 or data.shape[1] != len(labels):
        raise ValueError(f"write_mot: data shape {data.shape} does not match {len(labels)} labels")
    with open(path, "w", encoding="utf-8") as fh:
        fh.write(f"{name}\nversion=1\nnRows={data.shape[0]}\nnColumns={data.shape[1]}\n"
                 f"inDegrees={'yes' if in_degrees else 'no'}\nendheader\n")
        fh.write("\t".join(labels) + "\n")
        for row in data:
            fh.write("\t".join(f"{v:.8f}" for v in row) + "\n")
