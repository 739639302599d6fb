"""The package version (recorded in checkpoints and run manifests)."""
__version__ = "0.1.0"
