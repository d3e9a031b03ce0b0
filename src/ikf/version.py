"""The version of ikf (a leaf module: anything may import it)."""

__version__ = "0.6.0"
