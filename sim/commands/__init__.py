"""Sub-commands of ``relay-sim`` (one module each)."""
