"""The heterogeneous environment family: one module per system."""
