"""efis_nb: Explicit flows for implicit surfaces (EFIS), as a teaching library."""
__version__ = "0.1.0"
