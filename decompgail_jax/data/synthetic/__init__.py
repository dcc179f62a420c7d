"""The synthetic WOMD world: procedural road networks and traffic written as real Scenario protos.

Modules: geometry (polyline helpers), roads (network families, lane graph, conflict zones), signals
(fixed-time plans), behaviour (vectorised IDM / MOBIL / signal / stop / yield / pedestrian logic),
protos (fast Scenario writing), generate (one scenario from a seed; sharded datasets), stats
(realism statistics), render (matplotlib pictures).
"""
