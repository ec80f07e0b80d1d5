"""convoy-relay GCS bridge: the ground side (maps, feasible area, orbit tables, convoy
publisher, operator monitor). Imports ``companion``; never imported by it."""
