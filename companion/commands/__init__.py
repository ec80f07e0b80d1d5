"""Sub-commands of ``relay-companion`` (one module each)."""
