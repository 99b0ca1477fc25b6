"""The package version (one place; ``steermap_export.__version__`` re-exports it)."""

__version__ = "0.1.0"
