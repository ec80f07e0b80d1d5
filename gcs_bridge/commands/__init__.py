"""Sub-commands of ``relay-gcs`` (one module each)."""
