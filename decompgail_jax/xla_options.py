"""XLA compiler options shared by every jitted entry point that offers a fast-compile mode.

FAST_COMPILE: backend optimisation level 0 and no expensive LLVM passes. On CPU this roughly halves
compile time (a 1-layer nano forward+backward: 51 s -> 19 s), at the price of somewhat slower steps;
for smoke runs, tests and short demos, passed as `jax.jit(..., compiler_options=FAST_COMPILE)`.
"""
FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}
