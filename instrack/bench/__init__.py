"""The PIST benchmark: metrics, a predictions format, weight-free reference models, reports."""
