"""WOSAC sim-agents realism metrics (2025 and 2024 configs) as pure, jit-able JAX functions.

Modules: `config` (the challenge textprotos as frozen dataclasses), `kinematics`, `interaction`
(rounded-box distance, collision, TTC), `map_features` (road-edge distance, offroad, traffic-light
violations, pruned exact segment searches), `estimators` (histogram / Bernoulli log-likelihoods),
`wosac` (per-scene metrics, aggregation, buckets), `io` (rollout files and WOSAC submissions),
`scenes` / `scene_builder` (metric-ready scenes from parsed scenarios), `evaluate` (`evaluate_rollouts`,
the batched host driver).
Semantics follow the WOSAC notes (shared/notes/wosac.md) (waymo-open-dataset 1.6.7), quirks included.
"""
