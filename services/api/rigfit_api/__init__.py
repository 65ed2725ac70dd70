"""rigfit's gateway and the `rigfit` command line. Never imports bpy (renderer commands are delegated)."""

__version__ = "0.1.0"
