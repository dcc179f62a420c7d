"""The demo study (bin/demo): synthetic data -> BC -> DecompGAIL / PS-GAIL fine-tunes -> WOSAC metrics -> report."""
