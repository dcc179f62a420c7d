"""Preprocessing and agent-token parity with CAT-K (NVlabs/catk @ d238867) on one synthetic scenario.

The reference numbers are tests/fixtures/catk/catk_parity.npz, made by tools/catk_fixtures.py from
CAT-K's own code (README.md beside it: how, and every difference by design). Here our pipeline runs
on the same scenario (regenerated from its recorded arguments, byte-checked) and must give CAT-K's
agent tensors, map pieces and token indices. Tolerances: 1e-4 relative for positions (float32 global
coordinates ~5 km from the origin), 1e-4 rad for headings (compared wrapped: CAT-K keeps headings
unwrapped), exact for validity and types; token indices match teacher-forced (from CAT-K's start
pose) except float32 ties. Looser bounds, each with its reason where it is defined, cover CAT-K's
float32 map headings and the free-running token chains.

Token indices under CAT-K's own vocabulary need its token file, which is not in this repository:
`test_tokens_under_catk_vocab` runs only with CATK_ROOT pointing at a CAT-K checkout.
"""
import hashlib
import json
import os
import pickle
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import catk_fixture
from decompgail_jax.data import preprocess, scenario
from decompgail_jax.data.config import default_data_config
from decompgail_jax.data.synthetic import generate
from decompgail_jax.tokens import agent as ta
from decompgail_jax.tokens import config as tokcfg
from decompgail_jax.tokens.vocab import load_vocab

POS_RTOL = 1e-4
HEAD_ATOL = 1e-4
# CAT-K resamples map polylines and takes each piece's heading in float32 at global coordinates: an
# ulp of 0.5 mm over a 0.5 m segment is up to 1e-3 rad (ours is float64, then cast).
MAP_HEAD_ATOL = 1e-3
# Teacher-forced matching: a different token is only allowed where CAT-K's float32 could not tell (metres).
TIE_ATOL = 1e-3
# Free-running token chains: within the vocabulary's resolution (see _assert_tokens_match).
CHAIN_POS_ATOL = 0.1
CHAIN_HEAD_ATOL = 0.05


def _wrap(a):
  return (np.asarray(a, np.float64) + np.pi) % (2 * np.pi) - np.pi


def assert_heading_close(actual, desired, atol=HEAD_ATOL, err_msg=""):
  np.testing.assert_allclose(_wrap(np.asarray(actual, np.float64) - desired), 0.0, atol=atol, err_msg=err_msg)


@pytest.fixture(scope="module")
def ref():
  return catk_fixture.load()


@pytest.fixture(scope="module")
def scene(ref):
  params = json.loads(str(ref["scenario_params"]))
  data = generate.generate_scenario(params["seed"], params["index"], params["split"],
                                    max_tracks=params["max_tracks"], tiles=params["tiles"])
  assert hashlib.sha256(data).hexdigest() == str(ref["scenario_sha256"]), (
      "the synthetic generator's bytes changed: rerun tools/catk_fixtures.py (tests/fixtures/catk/README.md)")
  sc = scenario.parse_scenario(data)
  cfg = default_data_config()
  cfg.max_map_tokens = 4096  # above the scene's piece count: no nearest-first selection
  return preprocess.scene_from_scenario(sc, cfg)


@pytest.fixture(scope="module")
def n_agents(ref, scene):
  return int(scene.agent_mask.sum())


@pytest.fixture(scope="module")
def known(ref):
  """bool [N]: agents of the types CAT-K tokenizes (0-2); OTHER tracks (CAT-K type 3) are ours only."""
  return ref["agent_type"] <= 2


@pytest.fixture(scope="module")
def filled(scene, n_agents):
  """Our gap-filled 10 Hz states (CAT-K interpolates gaps in preprocessing, we before tokenizing)."""
  valid = scene.agent_valid & scene.agent_mask[:, None]
  xy, head, vel, valid = jax.jit(ta.fill_gaps)(scene.agent_xyz[..., :2], scene.agent_heading, scene.agent_vel, valid)
  return {k: np.asarray(v)[:n_agents] for k, v in (("xy", xy), ("heading", head), ("vel", vel), ("valid", valid))}


def test_fixture_covers_the_cases(ref, known):
  """The scenario exercises what the comparison is for: every agent type, OTHER tracks, gaps, a late
  agent, stop-sign lanes, signals and polygons."""
  assert set(np.unique(ref["agent_type"])) == {0, 1, 2, 3}
  assert (~known).sum() > 0
  v = ref["agent_valid_mask"]
  assert (v.argmax(1) > 0).any()  # first seen after step 0: back-extrapolated
  assert (ref["tok_catk_10hz_valid_mask"].sum() > v.sum())
  assert {2, 9} <= set(np.unique(ref["map_type"]))  # stop-sign lanes, polygons
  assert set(np.unique(ref["map_light_type"])) - {0}
  assert set(np.unique(ref["map_pl_type"])) == {0, 1, 2, 3}


def test_agent_set_roles_types_and_shape(ref, scene, n_agents):
  assert n_agents == len(ref["agent_id"])
  np.testing.assert_array_equal(np.asarray(scene.agent_id)[:n_agents], ref["agent_id"])
  np.testing.assert_array_equal(np.asarray(scene.agent_role)[:n_agents], ref["agent_role"])
  # CAT-K's type is proto type - 1 (OTHER -> 3); our model type maps OTHER to vehicle, the proto type is kept.
  np.testing.assert_array_equal(np.asarray(scene.agent_proto_type)[:n_agents] - 1, ref["agent_type"])
  np.testing.assert_array_equal(np.asarray(scene.agent_type)[:n_agents], np.where(ref["agent_type"] <= 2,
                                                                                    ref["agent_type"], 0))
  np.testing.assert_allclose(np.asarray(scene.agent_shape)[:n_agents], ref["agent_shape"], rtol=1e-6)


def test_agent_states_match_after_gap_filling(ref, scene, filled, n_agents):
  v = ref["agent_valid_mask"]
  np.testing.assert_array_equal(filled["valid"], v)
  np.testing.assert_allclose(filled["xy"][v], ref["agent_position"][..., :2][v], rtol=POS_RTOL)
  np.testing.assert_allclose(filled["vel"][v], ref["agent_velocity"][v], rtol=POS_RTOL, atol=1e-4)
  assert_heading_close(filled["heading"][v], ref["agent_heading"][v])
  # z is not gap-filled on our side (no consumer needs it); it matches on the logged steps.
  raw = np.asarray(scene.agent_valid)[:n_agents]
  np.testing.assert_allclose(np.asarray(scene.agent_xyz)[:n_agents, :, 2][raw], ref["agent_position"][..., 2][raw],
                             rtol=POS_RTOL)
  # Outside [first, last valid] both hold zeros.
  np.testing.assert_array_equal(ref["agent_position"][~v], 0.0)
  np.testing.assert_array_equal(filled["xy"][~v], 0.0)


def _map_pairs(ref, scene):
  """(CAT-K piece indices, ours, CAT-K's unpaired, ours unpaired).

  Lanes, road edges and road lines pair in order. CAT-K walks crosswalks, speed bumps and driveways
  in proto order as one group, we kind by kind, so polygon pieces pair by a minimum-cost assignment on
  their 3 points (a polygon walked both ways has pieces that share a first point); a pair more than
  5 cm apart is no pair.
  """
  from scipy.optimize import linear_sum_assignment

  k = int(scene.map_mask.sum())
  ours_pl, ref_pl = np.asarray(scene.map_pl_type)[:k], ref["map_pl_type"]
  lines_ref, lines_our = np.nonzero(ref_pl != 3)[0], np.nonzero(ours_pl != 3)[0]
  np.testing.assert_array_equal(ours_pl[lines_our], ref_pl[lines_ref])
  poly_ref, poly_our = np.nonzero(ref_pl == 3)[0], np.nonzero(ours_pl == 3)[0]
  p_ref = ref["map_traj_pos"][poly_ref].astype(np.float64).reshape(-1, 6)
  p_our = np.asarray(scene.map_pos)[poly_our].astype(np.float64).reshape(-1, 6)
  cost = np.linalg.norm(p_ref[:, None] - p_our[None], axis=-1)
  rows, cols = linear_sum_assignment(cost)
  ok = cost[rows, cols] < 0.05
  paired_ref, paired_our = poly_ref[rows[ok]], poly_our[cols[ok]]
  return (np.concatenate([lines_ref, paired_ref]), np.concatenate([lines_our, paired_our]),
          np.setdiff1d(poly_ref, paired_ref), np.setdiff1d(poly_our, paired_our))


def _arc(pos):
  return np.linalg.norm(np.diff(pos.astype(np.float64), axis=-2), axis=-1).sum(-1)


def test_map_pieces_match(ref, scene):
  r, o, r_alone, o_alone = _map_pairs(ref, scene)
  pos = np.asarray(scene.map_pos)
  np.testing.assert_allclose(pos[o], ref["map_traj_pos"][r], rtol=POS_RTOL)
  assert_heading_close(np.asarray(scene.map_theta)[o], ref["map_traj_theta"][r], atol=MAP_HEAD_ATOL)
  for ours, theirs in (("map_type", "map_type"), ("map_pl_type", "map_pl_type"), ("map_light", "map_light_type")):
    np.testing.assert_array_equal(np.asarray(getattr(scene, ours))[o], ref[theirs][r], err_msg=ours)
  # A polygon side of exactly whole metres (synthetic driveways are 6 m wide), walked both ways, gives a
  # run whose 0.5 m resampling ends right on the tail threshold: CAT-K's float32 and our float64 arc
  # lengths fall on either side, so one has a short tail piece the other lacks (one each way here).
  assert len(r_alone) <= 2 and len(o_alone) <= 2, (len(r_alone), len(o_alone))
  assert (_arc(ref["map_traj_pos"][r_alone]) < 4.75).all() and (_arc(pos[o_alone]) < 4.75).all()
  assert len(r) + len(r_alone) == len(ref["map_traj_theta"])


def _tokenize(scene, table):
  return jax.jit(ta.tokenize_scene)(scene, table)


def _start_poses(ref, prefix):
  """CAT-K's start pose of every token k: pos [N, 18, 2], heading [N, 18].

  Token 0 starts at the (back-extrapolated) log at step 0: CAT-K steps the first valid pose back at
  its velocity, 0.1 s a step. Token k >= 1 starts at the chain pose k-1, or at the raw pose at step 5k
  where token k-1 is invalid (the re-anchoring).
  """
  valid, pos, vel = ref["agent_valid_mask"], ref["agent_position"][..., :2], ref["agent_velocity"]
  t0 = valid.argmax(1)
  n = np.arange(len(t0))
  pos0 = pos[n, t0] - t0[:, None] * 0.1 * vel[n, t0]  # t0 is 0 or under 5 for every agent here
  head0 = ref[f"{prefix}_10hz_heading"][:, 0]
  prev_valid = ref[f"{prefix}_valid_mask"][:, :-1, None]
  rest = np.where(prev_valid, ref[f"{prefix}_gt_pos"][:, :-1], ref[f"{prefix}_gt_pos_raw"][:, :-1])
  rest_h = np.where(prev_valid[..., 0], ref[f"{prefix}_gt_heading"][:, :-1], ref[f"{prefix}_gt_head_raw"][:, :-1])
  return (np.concatenate([pos0[:, None], rest], 1).astype(np.float32),
          np.concatenate([head0[:, None], rest_h], 1).astype(np.float32))


def _end_box_dist(table, types, idx, pos, head, tgt_pos, tgt_head):
  """float64 mean corner distance [K] between token idx placed at (pos, head) and the target box."""
  traj = np.asarray(table.traj, np.float64)[types, idx, -1]  # [K, 3]
  size = np.asarray(table.box_size, np.float64)[types]

  def corners(p, h):
    lx = np.array([0.5, 0.5, -0.5, -0.5]) * size[:, :1]
    ly = np.array([0.5, -0.5, -0.5, 0.5]) * size[:, 1:]
    c, s = np.cos(h)[:, None], np.sin(h)[:, None]
    return np.stack([p[:, :1] + c * lx - s * ly, p[:, 1:] + s * lx + c * ly], -1)

  pos, head = np.asarray(pos, np.float64), np.asarray(head, np.float64)
  c, s = np.cos(head), np.sin(head)
  end = pos + np.stack([c * traj[:, 0] - s * traj[:, 1], s * traj[:, 0] + c * traj[:, 1]], -1)
  tgt = corners(np.asarray(tgt_pos, np.float64), np.asarray(tgt_head, np.float64))
  return np.linalg.norm(corners(end, head + traj[:, 2]) - tgt, axis=-1).mean(-1)


def _assert_tokens_match(tok, table, ref, prefix, n, known):
  def ours(name):
    return np.asarray(getattr(tok, name))[:n][known]

  def theirs(name):
    return ref[f"{prefix}_{name}"][known]

  # Vocabulary-free parts: validity after back-extrapolation and the raw (cleaned) log at 2 Hz.
  np.testing.assert_array_equal(ours("valid"), theirs("valid_mask"))
  np.testing.assert_array_equal(ours("gt_valid_raw"), theirs("gt_valid_raw"))
  raw = theirs("gt_valid_raw")
  np.testing.assert_allclose(ours("gt_pos_raw")[raw], theirs("gt_pos_raw")[raw], rtol=POS_RTOL)
  assert_heading_close(ours("gt_head_raw")[raw], theirs("gt_head_raw")[raw])

  # Matching, teacher-forced: from CAT-K's own start pose our matcher picks CAT-K's token.
  v = theirs("valid_mask")
  types = ref["agent_type"][known]
  pos, head = (x[known] for x in _start_poses(ref, prefix))
  assert (ref["agent_valid_mask"][known].argmax(1) < 5).all()  # _start_poses' token 0
  tgt_pos, tgt_head = theirs("gt_pos_raw"), theirs("gt_head_raw")
  match = jax.jit(jax.vmap(jax.vmap(ta.match_token, (None, None, 0, 0, 0, 0)), (0, 0, 0, 0, 0, 0)))
  idx, _ = match(table.end_box[types], table.box_size[types], pos, head, tgt_pos, tgt_head)
  idx, want = np.asarray(idx), theirs("gt_idx")
  differ = v & (idx != want)
  # CAT-K compares the boxes at global coordinates in float32: tokens within an ulp or so of each other
  # (0.5 mm here) are a tie it may break either way. Every other token must be CAT-K's.
  a, k = np.nonzero(differ)
  d_ours = _end_box_dist(table, types[a], idx[a, k], pos[a, k], head[a, k], tgt_pos[a, k], tgt_head[a, k])
  d_catk = _end_box_dist(table, types[a], want[a, k], pos[a, k], head[a, k], tgt_pos[a, k], tgt_head[a, k])
  assert differ.sum() <= max(2, 0.01 * v.sum()), f"{differ.sum()} of {v.sum()} teacher-forced tokens differ"
  np.testing.assert_allclose(d_ours, d_catk, atol=TIE_ATOL, rtol=0)

  # The free-running chains: both place the tokens in float32 at global coordinates (~5 km here, an ulp
  # of 0.5 mm), CAT-K as box corners, we as poses, so the poses drift apart by about 0.5 mm a step
  # and a near-tie (vocabulary tokens 2-5 cm apart) can then go either way; after that the two chains
  # follow the log with different tokens. They agree within the vocabulary's resolution everywhere,
  # and on most tokens (89-95% here; a broken chain update would fall far below).
  same = ours("idx")[v] == theirs("gt_idx")[v]
  assert same.mean() > 0.8, f"only {same.mean():.3f} of the chain tokens agree"
  np.testing.assert_allclose(ours("pos")[v], theirs("gt_pos")[v], atol=CHAIN_POS_ATOL, rtol=0)
  assert_heading_close(ours("heading")[v], theirs("gt_heading")[v], atol=CHAIN_HEAD_ATOL)
  # Invalid tokens: both zero-fill the pose (CAT-K's index there is an argmin from a re-anchored pose,
  # ours is 0, and neither is used).
  np.testing.assert_array_equal(ours("pos")[~v], 0.0)
  np.testing.assert_array_equal(theirs("gt_pos")[~v], 0.0)


def test_tokens_under_our_vocab(ref, scene, n_agents, known):
  """CAT-K's TokenProcessor run with our vocabulary (tools/catk_fixtures.py) and our tokenizer agree."""
  table = ta.vocab_table(load_vocab(tokcfg.synthetic_tokens_config().vocab_path))
  _assert_tokens_match(_tokenize(scene, table), table, ref, "tok_ours", n_agents, known)


def _catk_vocab_table(root: Path) -> ta.VocabTable:
  """CAT-K's agent_vocab_555_s2 as our table: CAT-K's boxes as they are, each pose read back from its
  box as CAT-K does (centre = mean of the corners, heading = front-left minus rear-left)."""
  with open(root / "src" / "smart" / "tokens" / "agent_vocab_555_s2.pkl", "rb") as f:
    token_all = pickle.load(f)["token_all"]
  boxes = np.stack([np.asarray(token_all[k], np.float32) for k in tokcfg.TYPE_NAMES])  # [3, V, 6, 4, 2]
  centre = boxes.mean(-2)
  d = boxes[..., 0, :] - boxes[..., 3, :]
  traj = np.concatenate([centre, np.arctan2(d[..., 1], d[..., 0])[..., None]], -1)
  size = np.asarray(tokcfg.box_sizes(tokcfg.tokens_config()), np.float32)
  return ta.VocabTable(traj=jnp.asarray(traj), boxes=jnp.asarray(boxes), box_size=jnp.asarray(size))


def test_tokens_under_catk_vocab(ref, scene, n_agents, known):
  root = os.environ.get("CATK_ROOT")
  if not root:
    pytest.skip("CATK_ROOT (a CAT-K checkout) is not set: CAT-K's token file is not in this repository")
  table = _catk_vocab_table(Path(root))
  _assert_tokens_match(_tokenize(scene, table), table, ref, "tok_catk", n_agents, known)
