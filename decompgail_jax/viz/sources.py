"""Finding scenarios for the renderer: scenario TFRecord files named by a glob, looked up by id."""
from __future__ import annotations

import glob as globlib
import os

from decompgail_jax.data import tfrecord
from decompgail_jax.data.scenario import Scenario, parse_scenario
from decompgail_jax.errors import UserError


def expand_glob(pattern: str) -> list[str]:
  """The files matching `pattern` (sorted); a pattern matching nothing is a one-line error."""
  files = sorted(f for f in globlib.glob(os.path.expanduser(pattern)) if os.path.isfile(f))
  if not files:
    raise FileNotFoundError(f"{pattern}: no scenario files match")
  return files


def iter_scenarios(files, wanted: set[str] | None = None):
  """Yields parsed `Scenario`s from TFRecord `files`, in file order.

  With `wanted`, only scenarios whose id is in it are fully parsed (the id is read from the proto
  first, which is cheap) and the scan stops once all were found.
  """
  from waymo_open_dataset.protos import scenario_pb2

  left = None if wanted is None else set(wanted)
  for path in files:
    for i, data in enumerate(tfrecord.read_tfrecord(path)):
      proto = scenario_pb2.Scenario()
      try:
        proto.ParseFromString(data)
      except Exception as e:
        raise UserError(f"{path} record {i}: not a Scenario proto ({e})") from None
      if left is not None and proto.scenario_id not in left:
        continue
      yield parse_scenario(proto, source=f"{path} record {i}")
      if left is not None:
        left.discard(proto.scenario_id)
        if not left:
          return


def find_scenarios(files, ids) -> dict[str, Scenario]:
  """{id: Scenario} for every id in `ids`; an id found in none of `files` is a one-line error."""
  ids = [str(i) for i in ids]
  found = {sc.scenario_id: sc for sc in iter_scenarios(files, set(ids))}
  missing = [i for i in ids if i not in found]
  if missing:
    where = files[0] if len(files) == 1 else f"{len(files)} files ({files[0]} ...)"
    raise UserError(f"scenario_id {missing[0]} not found in {where}"
                    + (f" ({len(missing)} ids missing)" if len(missing) > 1 else ""))
  return found
