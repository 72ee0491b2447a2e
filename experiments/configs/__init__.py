"""ml_collections configs, one per named setting; each `get_config()` docstring shows its launch."""
