"""Pictures of runs (matplotlib; nothing imports this package)."""
