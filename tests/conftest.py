"""Test set-up (before JAX initialises): 8 fake CPU devices for the multi-device tests, and XLA's
fast-compile settings (xla_options.FAST_COMPILE) for every compile, as bin/test sets them."""
import os

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=8 --xla_backend_optimization_level=0 "
                      "--xla_llvm_disable_expensive_passes=true")
os.environ.setdefault("JAX_PLATFORMS", "cpu")
