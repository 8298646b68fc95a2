"""The stages of `benchmarks.device_run`, one module each; none imports JAX until it runs."""
