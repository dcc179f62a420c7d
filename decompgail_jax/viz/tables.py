"""The metrics table of evaluation JSONs, in the layout of the paper's Table 2 (as markdown).

An evaluation JSON is {"scenarios": {...}, "aggregate": {field: value}, "buckets": {...}} where
`aggregate` holds the dataset means of the `SimAgentMetrics` fields and `buckets` the
`SimAgentsBucketedMetrics` (realism_meta_metric, kinematic_metrics, interactive_metrics,
map_based_metrics, min_ade, ...). A missing or non-numeric field is shown as "–".
"""
from __future__ import annotations

import dataclasses
import json
import math
import os

from decompgail_jax.errors import UserError

MISSING = "–"


@dataclasses.dataclass(frozen=True)
class Column:
  """One table column: its header, whether higher is better, and where to read it (first hit wins)."""
  name: str
  higher_is_better: bool
  sources: tuple[tuple[str, str], ...]


COLUMNS = (
    Column("Metametric", True, (("buckets", "realism_meta_metric"), ("aggregate", "metametric"))),
    Column("Kinematic", True, (("buckets", "kinematic_metrics"),)),
    Column("Interactive", True, (("buckets", "interactive_metrics"),)),
    Column("Map-based", True, (("buckets", "map_based_metrics"),)),
    Column("Collision likelihood", True, (("aggregate", "collision_indication_likelihood"),
                                          ("buckets", "collision_indication_likelihood"))),
    Column("Offroad likelihood", True, (("aggregate", "offroad_indication_likelihood"),
                                        ("buckets", "offroad_indication_likelihood"))),
    Column("minADE", False, (("buckets", "min_ade"), ("aggregate", "min_average_displacement_error"))),
)


def load_eval(path: str | os.PathLike) -> dict:
  """Reads an evaluation JSON (a one-line error for a missing file, bad JSON or a non-object)."""
  path = os.fspath(path)
  if not os.path.isfile(path):
    raise FileNotFoundError(f"{path}: evaluation JSON not found")
  try:
    with open(path) as f:
      data = json.load(f)
  except (json.JSONDecodeError, UnicodeDecodeError) as e:
    raise UserError(f"{path}: not valid JSON ({e})") from None
  if not isinstance(data, dict):
    raise UserError(f"{path}: expected a JSON object with aggregate / buckets, got {type(data).__name__}")
  return data


def _number(v) -> float | None:
  if isinstance(v, bool) or not isinstance(v, (int, float)):
    return None
  v = float(v)
  return v if math.isfinite(v) else None


def table_row(evaluation: dict, columns=COLUMNS) -> dict[str, float | None]:
  """{column name: value or None} read from one evaluation dict."""
  row = {}
  for col in columns:
    val = None
    for section, field in col.sources:
      part = evaluation.get(section)
      if isinstance(part, dict) and field in part:
        val = _number(part[field])
        if val is not None:
          break
    row[col.name] = val
  return row


def mean_std_row(evaluations, columns=COLUMNS) -> dict[str, tuple[float, float] | None]:
  """{column: (mean, population std) over the evaluations that have it, or None} (e.g. over seeds)."""
  rows = [table_row(e, columns) for e in evaluations]
  out = {}
  for col in columns:
    vals = [r[col.name] for r in rows if r[col.name] is not None]
    if not vals:
      out[col.name] = None
      continue
    m = sum(vals) / len(vals)
    out[col.name] = (m, math.sqrt(sum((v - m) ** 2 for v in vals) / len(vals)))
  return out


def _center(v):
  return v[0] if isinstance(v, tuple) else v


def _fmt(v, digits: int) -> str:
  if v is None:
    return MISSING
  if isinstance(v, tuple):
    return f"{v[0]:.{digits}f} ± {v[1]:.{digits}f}"
  return f"{v:.{digits}f}"


def markdown_table(names, rows, columns=COLUMNS, digits: int = 4, bold_best: bool = True,
                   transpose: bool = False) -> str:
  """A markdown table: one row per run (as in the paper), or one column per run with `transpose`.

  `rows[i]` maps column name -> float, (mean, std) or None. The best value of a column (highest,
  or lowest for minADE) is bold when at least two runs have it.
  """
  names, rows = list(names), list(rows)
  cells = [[_fmt(r.get(c.name), digits) for c in columns] for r in rows]
  if bold_best:
    for j, c in enumerate(columns):
      vals = [_center(r.get(c.name)) for r in rows]
      have = [v for v in vals if v is not None]
      if len(have) >= 2:
        best = max(have) if c.higher_is_better else min(have)
        for i, v in enumerate(vals):
          if v is not None and round(v, digits) == round(best, digits):
            cells[i][j] = f"**{cells[i][j]}**"
  headers = [f"{c.name} {'↑' if c.higher_is_better else '↓'}" for c in columns]
  if transpose:
    lines = ["| Metric | " + " | ".join(names) + " |", "|---|" + "---:|" * len(names)]
    lines += [f"| {h} | " + " | ".join(cells[i][j] for i in range(len(names))) + " |" for j, h in enumerate(headers)]
  else:
    lines = ["| Model | " + " | ".join(headers) + " |", "|---|" + "---:|" * len(headers)]
    lines += [f"| {n} | " + " | ".join(cells[i]) + " |" for i, n in enumerate(names)]
  return "\n".join(lines) + "\n"


def parse_markdown_table(text: str) -> dict[str, list[str]]:
  """{first cell: the other cells} of every body row of the `markdown_table`s in `text` (the inverse
  reading, for checking reports)."""
  rows = {}
  for line in text.splitlines():
    if line.startswith("| ") and not line.startswith("| Model"):
      cells = [c.strip() for c in line.strip().strip("|").split("|")]
      rows[cells[0]] = cells[1:]
  return rows


def run_names(paths) -> list[str]:
  """File stems; where two stems collide, the parent directory is prefixed (runs/a/eval.json -> a/eval)."""
  paths = [os.fspath(p) for p in paths]
  stems = [os.path.splitext(os.path.basename(p))[0] for p in paths]
  out = []
  for p, s in zip(paths, stems):
    if stems.count(s) > 1:
      parent = os.path.basename(os.path.dirname(os.path.abspath(p)))
      s = f"{parent}/{s}"
    out.append(s)
  return out
