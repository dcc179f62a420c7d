"""Writing `scenario_pb2.Scenario` protos fast.

The bulky repeated messages (track states, map polylines, signal lane states) are encoded with numpy
straight into protobuf wire format and merged into the message; the result is parsed once and
re-serialised deterministically, so the bytes are canonical and equal to what the protobuf library
itself would write for the same content.
"""
from __future__ import annotations

import dataclasses

import numpy as np

# Wire-format tags (field number << 3 | wire type).
_STATE_DTYPE = np.dtype([
    ("tag", "u1"), ("len", "u1"),
    ("t_cx", "u1"), ("cx", "<f8"), ("t_cy", "u1"), ("cy", "<f8"), ("t_cz", "u1"), ("cz", "<f8"),
    ("t_l", "u1"), ("l", "<f4"), ("t_w", "u1"), ("w", "<f4"), ("t_h", "u1"), ("h", "<f4"),
    ("t_hd", "u1"), ("hd", "<f4"), ("t_vx", "u1"), ("vx", "<f4"), ("t_vy", "u1"), ("vy", "<f4"),
    ("t_valid", "u1"), ("valid", "u1")])
_STATE_TAGS = dict(tag=0x1A, t_cx=0x11, t_cy=0x19, t_cz=0x21, t_l=0x2D, t_w=0x35, t_h=0x3D, t_hd=0x45, t_vx=0x4D,
                   t_vy=0x55, t_valid=0x58)
_POINT_DTYPE = np.dtype([("tag", "u1"), ("len", "u1"), ("tx", "u1"), ("x", "<f8"), ("ty", "u1"), ("y", "<f8"),
                         ("tz", "u1"), ("z", "<f8")])


def varint(n: int) -> bytes:
  n = int(n)
  if n < 0:
    n += 1 << 64
  out = bytearray()
  while True:
    b = n & 0x7F
    n >>= 7
    if n:
      out.append(b | 0x80)
    else:
      out.append(b)
      return bytes(out)


def _field(tag: int, payload: bytes) -> bytes:
  return bytes([tag]) + varint(len(payload)) + payload


def points_bytes(tag: int, xyz: np.ndarray) -> bytes:
  """A repeated MapPoint field (tag = its wire tag in the parent message) for points [n, 3]."""
  rec = np.zeros(len(xyz), _POINT_DTYPE)
  rec["tag"], rec["len"], rec["tx"], rec["ty"], rec["tz"] = tag, 27, 0x09, 0x11, 0x19
  rec["x"], rec["y"], rec["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
  return rec.tobytes()


@dataclasses.dataclass(frozen=True)
class TrackArrays:
  """Tracks in the global frame (A tracks, T steps); invalid states must already be zero.

  Attributes: ids i64 [A]; object_type i32 [A]; x, y, z, heading, vx, vy f64 [A, T];
  length, width, height f64 [A, T]; valid bool [A, T].
  """
  ids: np.ndarray
  object_type: np.ndarray
  x: np.ndarray
  y: np.ndarray
  z: np.ndarray
  heading: np.ndarray
  vx: np.ndarray
  vy: np.ndarray
  length: np.ndarray
  width: np.ndarray
  height: np.ndarray
  valid: np.ndarray


def tracks_bytes(tr: TrackArrays) -> bytes:
  """The Scenario.tracks field (tag 2), all tracks, in wire format."""
  A, T = tr.x.shape
  rec = np.zeros((A, T), _STATE_DTYPE)
  for k, v in _STATE_TAGS.items():
    rec[k] = v
  rec["len"] = _STATE_DTYPE.itemsize - 2
  rec["cx"], rec["cy"], rec["cz"] = tr.x, tr.y, tr.z
  rec["l"], rec["w"], rec["h"] = tr.length, tr.width, tr.height
  rec["hd"], rec["vx"], rec["vy"], rec["valid"] = tr.heading, tr.vx, tr.vy, tr.valid
  rec["len"][~tr.valid] = 0  # invalid states are empty (all-zero) messages
  raw = rec.view(np.uint8).reshape(A, T, _STATE_DTYPE.itemsize)
  keep = tr.valid[..., None] | (np.arange(_STATE_DTYPE.itemsize) < 2)[None, None, :]
  flat = raw[keep].tobytes()
  sizes = np.where(tr.valid, _STATE_DTYPE.itemsize, 2).sum(1)
  ends = np.cumsum(sizes)
  out = []
  for a in range(A):
    states = flat[ends[a] - sizes[a]:ends[a]]
    body = b"\x08" + varint(int(tr.ids[a])) + b"\x10" + varint(int(tr.object_type[a])) + states
    out.append(_field(0x12, body))
  return b"".join(out)


def dynamic_states_bytes(lane_ids: np.ndarray, states: np.ndarray, stop_xyz: np.ndarray) -> bytes:
  """The Scenario.dynamic_map_states field (tag 7): one DynamicMapState per row of states [T, S]."""
  T, S = states.shape
  cache: dict[tuple[int, int], bytes] = {}
  pts = [points_bytes(0x1A, stop_xyz[k:k + 1]) for k in range(S)]
  out = []
  for t in range(T):
    parts = []
    for k in range(S):
      key = (k, int(states[t, k]))
      b = cache.get(key)
      if b is None:
        b = _field(0x0A, b"\x08" + varint(int(lane_ids[k])) + b"\x10" + varint(key[1]) + pts[k])
        cache[key] = b
      parts.append(b)
    out.append(_field(0x3A, b"".join(parts)))
  return b"".join(out)


def build_scenario(*, scenario_id: str, num_steps: int, current_time_index: int, sdc_track_index: int,
                   tracks: TrackArrays, tracks_to_predict, objects_of_interest, map_features,
                   signal_lane_ids: np.ndarray, signal_states: np.ndarray, signal_stop_xyz: np.ndarray) -> bytes:
  """Serialised Scenario bytes (canonical, deterministic).

  map_features: list of dicts with keys id, kind ('lane', 'road_line', 'road_edge', 'crosswalk',
  'speed_bump', 'driveway', 'stop_sign'), xyz f64 [n, 3] (the polyline / polygon / stop-sign position)
  and, per kind, type, speed_limit_mph, entry, exit, left, right (neighbour tuples
  (feature_id, self_start, self_end, nb_start, nb_end)), lanes (stop-sign lane ids).
  tracks_to_predict: list of (track_index, difficulty).
  """
  from waymo_open_dataset.protos import scenario_pb2

  sc = scenario_pb2.Scenario()
  sc.scenario_id = scenario_id
  sc.timestamps_seconds.extend(np.round(np.arange(num_steps) * 0.1, 6).tolist())
  sc.current_time_index = current_time_index
  sc.sdc_track_index = sdc_track_index
  sc.objects_of_interest.extend(int(i) for i in objects_of_interest)
  for idx, diff in tracks_to_predict:
    sc.tracks_to_predict.add(track_index=int(idx), difficulty=int(diff))
  for f in map_features:
    mf = sc.map_features.add()
    mf.id = int(f["id"])
    kind = f["kind"]
    if kind == "lane":
      ln = mf.lane
      ln.speed_limit_mph = float(f["speed_limit_mph"])
      ln.type = int(f["type"])
      ln.interpolating = bool(f.get("interpolating", False))
      ln.entry_lanes.extend(f["entry"])
      ln.exit_lanes.extend(f["exit"])
      for tgt, nbs in ((ln.left_neighbors, f["left"]), (ln.right_neighbors, f["right"])):
        for fid, a0, a1, b0, b1 in nbs:
          tgt.add(feature_id=int(fid), self_start_index=int(a0), self_end_index=int(a1),
                  neighbor_start_index=int(b0), neighbor_end_index=int(b1))
      ln.MergeFromString(points_bytes(0x42, f["xyz"]))
    elif kind in ("road_line", "road_edge"):
      sub = getattr(mf, kind)
      sub.type = int(f["type"])
      sub.MergeFromString(points_bytes(0x12, f["xyz"]))
    elif kind in ("crosswalk", "speed_bump", "driveway"):
      getattr(mf, kind).MergeFromString(points_bytes(0x0A, f["xyz"]))
    elif kind == "stop_sign":
      ss = mf.stop_sign
      ss.lane.extend(int(l) for l in f["lanes"])
      ss.MergeFromString(points_bytes(0x12, f["xyz"][:1]))
    else:
      raise ValueError(f"unknown map feature kind {kind!r}")
  raw = (sc.SerializeToString() + tracks_bytes(tracks)
         + dynamic_states_bytes(signal_lane_ids, signal_states, signal_stop_xyz))
  out = scenario_pb2.Scenario.FromString(raw)
  return out.SerializeToString(deterministic=True)
