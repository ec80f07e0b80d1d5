"""The operator monitor: a Zenoh-fed state model and a self-contained local web page."""
